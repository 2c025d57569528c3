"""A whole mission with every service core in one process, stepped in simulation time.

The same cores `make demo` runs as processes, wired by the service table, without the network
and without the wall clock: the simulator ticks at its rate, every message goes through the wire
codec to each service that reads its topic, the trainer ticks at its rate in simulation time and
its queries are answered by the service that serves them. Processing takes no simulated time
(the real stack adds its latencies), and the result is deterministic: run it twice, get the same
mission. It runs as fast as the CPU allows, so it is the tool for studying the learning loop
(e.g. the IoU over the first learning steps) and for comparing settings side by side.

    python -m evaluation.lockstep_mission --duration 30 --set trainer.updates_per_step=8 --set 'trainer.hidden=[64,4,64]'
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import defaultdict, deque
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

from evaluation.confidence_ablation import AblationCurve, run_confidence_ablation
from evaluation.mission_scorer import MissionScorer, finite_mean
from services.simulator.scenarios import SCENARIOS
from shared.argument_types import bounded
from shared.codec import through_the_wire
from shared.service_core import Envelope, InputDelivery, ServiceCore
from shared.service_main import CANNOT_START_ERRORS, cannot_start_line, load_service, load_settings
from shared.service_runner import RESYNC_BEHIND_S, next_tick_due, tick_period_s
from shared.service_table import SERVICES, ServiceSpec, unknown_services
from shared.settings import TorchServiceSettings


def tick_schedule(now_ns: int, due_ns: int, period_ns: int) -> tuple[bool, int]:
    """Whether a ticker is due at `now_ns`, and when it is due next, by the runner's own rule
    (next_tick_due): counted from the 20 ms step that found it due, a 250 ms period would come
    every 260 ms. Simulation time, unlike the runner's clock, can go back (a relaunched
    simulator): the schedule then starts over from now."""
    if due_ns - now_ns > period_ns:
        due_ns = now_ns
    if now_ns < due_ns:
        return False, due_ns
    return True, round(next_tick_due(due_ns, period_ns, now_ns, RESYNC_BEHIND_S * 1e9))


@dataclass
class LockstepService:
    spec: ServiceSpec
    core: ServiceCore
    period_ns: int  # tick period in simulation time; 0 for services that do not tick
    next_tick_ns: int = 0
    deliver: InputDelivery = field(init=False)

    def __post_init__(self):
        self.deliver = InputDelivery(self.core)


class CannotStart(ValueError):
    """What a service would refuse to start on (settings, files), said as the service says it, in one line."""


class LockstepMission:
    """Every core of the service table; `settings[name]` overrides that service's settings."""

    def __init__(self, settings: dict[str, dict] | None = None):
        settings = settings or {}
        problem = unknown_services(settings)
        if problem:
            raise ValueError(problem)
        self._modules = {spec.name: load_service(spec.name)[1] for spec in SERVICES}
        # The settings read the environment and are checked as the services' own are.
        self._settings = {}
        for spec in SERVICES:
            try:
                self._settings[spec.name] = load_settings(spec, self._modules[spec.name], **settings.get(spec.name, {}))
            except ValueError as exc:
                raise CannotStart(cannot_start_line(spec.name, exc)) from exc
        self.robot = self._settings["simulator"].robot  # the robot the mission simulates
        # One process stands in for all of them: it gives torch the most threads any of them asks
        # for, until close() gives the caller theirs back.
        torch_services = [s for s in self._settings.values() if isinstance(s, TorchServiceSettings)]
        self._process = ExitStack()
        self._process.enter_context(max(torch_services, key=lambda s: s.torch_threads).process_configured())
        self.services: list[LockstepService] = []
        self.time_ns = 0
        try:
            for spec in SERVICES:
                self.services.append(self._launch(spec))
        except BaseException:
            self.close()  # the cores built so far, then the caller's threads
            raise
        self._wire()

    def _launch(self, spec: ServiceSpec) -> LockstepService:
        settings = self._settings[spec.name]
        try:
            core = self._modules[spec.name].build_core(settings)
        except CANNOT_START_ERRORS as exc:  # a missing checkpoint, an unusable store
            raise CannotStart(cannot_start_line(spec.name, exc)) from exc
        period_s = tick_period_s(spec, settings)
        # As fast as possible (tick_hz 0) is once per simulator step here; a service launched (or
        # relaunched) mid-mission ticks first now, as the runner does, then on its own schedule.
        period_ns = 0 if period_s is None else max(1, round(period_s * 1e9))
        return LockstepService(spec, core, period_ns, next_tick_ns=self.time_ns)

    def _wire(self) -> None:
        self.readers = defaultdict(list)
        self.servers = {}
        for s in self.services:
            for topic in s.spec.reads:
                self.readers[topic].append(s)
            for topic in s.spec.serves:
                self.servers[topic] = s
        self.simulator = next(s for s in self.services if s.spec.name == "simulator")

    def relaunch(self, name: str) -> None:
        """Start one service over as a relaunched process: its core closed, a fresh one built with
        the same settings (what it persists, it finds again); the others keep their state and see
        its stream start over."""
        i = next(i for i, s in enumerate(self.services) if s.spec.name == name)
        old = self.services.pop(i)  # out of the list first: close() must not close it twice
        old.core.close()
        self.services.insert(i, self._launch(old.spec))
        self._wire()

    def run(self, duration_s: float, observe=None, progress_every_s: float = 10.0) -> None:
        """Step until `duration_s` of simulated time; `observe(envelope)` sees every message."""
        deadline = int(duration_s * 1e9)
        next_progress = self.time_ns / 1e9 + progress_every_s  # a run may carry on from a later time
        wall = time.monotonic()
        while self.time_ns < deadline:
            # Simulation time is the simulator's clock: its tick advances it; the other tickers
            # follow it, and start their schedule over when it goes back (a relaunched simulator).
            produced = self.simulator.core.tick()
            self.time_ns = max((e.message.header.stamp_ns for e in produced), default=self.time_ns)
            self._dispatch(produced, observe)
            for s in self.services:
                if s is self.simulator or not s.period_ns:
                    continue
                due, s.next_tick_ns = tick_schedule(self.time_ns, s.next_tick_ns, s.period_ns)
                if due:
                    self._dispatch(s.core.tick(), observe, asker=s)
            if self.time_ns / 1e9 >= next_progress:
                rate = self.time_ns / 1e9 / max(time.monotonic() - wall, 1e-9)
                print(f"[lockstep] sim {self.time_ns / 1e9:6.1f} s  ({rate:.2f}x real time)", file=sys.stderr)
                next_progress += progress_every_s

    def _dispatch(self, produced: list[Envelope], observe, asker: LockstepService | None = None) -> None:
        queue = deque((e, asker) for e in produced)
        while queue:
            envelope, origin = queue.popleft()
            if envelope.is_query:
                reply = self.servers[envelope.topic].core.answer(through_the_wire(envelope, request=True))
                if reply is not None and origin is not None:
                    answer = through_the_wire(Envelope(envelope.topic, envelope.robot, reply))
                    queue.extend((e, origin) for e in origin.deliver(answer))
                continue
            received = through_the_wire(envelope)
            if observe is not None:
                observe(received)
            for reader in self.readers[received.topic]:
                queue.extend((e, reader) for e in reader.deliver(received))

    def close(self) -> None:
        # The caller's threads back last, whatever a core's close raises; cores close in reverse.
        with self._process, ExitStack() as cores:
            for s in self.services:
                cores.callback(s.core.close)


def _parse_overrides(pairs: list[str]) -> dict[str, dict]:
    out: dict[str, dict] = defaultdict(dict)
    for pair in pairs:
        name, sep, value = pair.partition("=")
        service, dot, setting = name.partition(".")
        if not sep or not dot:
            raise ValueError(f"--set takes service.field=value, got {pair!r}")
        try:  # JSON for numbers, lists and booleans; anything else is a string setting
            out[service][setting] = json.loads(value)
        except json.JSONDecodeError:
            out[service][setting] = value
    problem = unknown_services(out)
    if problem:
        raise ValueError(f"--set: {problem}")
    return dict(out)


def run_lockstep(
    duration_s: float,
    settings: dict[str, dict] | None = None,
    scenario: str = "outdoor",
    seed: int = 0,
    ablation_steps: int = 0,
) -> tuple[MissionScorer, AblationCurve | None]:
    """A fresh mission (its own graph store and trainer checkpoint), scored like `make demo`;
    with `ablation_steps`, followed by figure abl1 on the graph it left, as `make demo` does."""
    ablation = None
    with tempfile.TemporaryDirectory(prefix="ptp-lockstep-") as state:
        merged = {name: dict(values) for name, values in (settings or {}).items()}
        for own in ("scenario", "seed"):  # the mission's own arguments set these: not overwritten silently
            if own in merged.get("simulator", {}):
                raise CannotStart(f"simulator.{own}: the mission's own argument, --{own}, sets it")
        merged.setdefault("simulator", {}).update(scenario=scenario, seed=seed)
        merged.setdefault("self_supervision", {}).setdefault("store_path", str(Path(state) / "graph.sqlite"))
        merged.setdefault("trainer", {}).setdefault("checkpoint_path", str(Path(state) / "trainer.pt"))
        mission = LockstepMission(merged)
        scorer = MissionScorer(robot=mission.robot)  # as its settings say, the environment's included
        try:
            mission.run(duration_s, scorer.observe)
        finally:
            mission.close()
        if ablation_steps and scorer.visited:
            ablation = run_confidence_ablation(
                Path(merged["self_supervision"]["store_path"]),
                scorer.material_maps,
                set(scorer.visited),
                steps=ablation_steps,
                settings=merged,
            )
    return scorer, ablation


def argument_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m evaluation.lockstep_mission", description=__doc__)
    parser.add_argument("--duration", type=bounded(0, above=True), default=30.0, help="simulated seconds")
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), default="outdoor")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="SERVICE.FIELD=VALUE")
    parser.add_argument(
        "--abl1", type=bounded(0, whole=True), default=0, metavar="STEPS", help="then figure abl1 for STEPS steps"
    )
    return parser


def main(argv=None) -> int:
    parser = argument_parser()
    args = parser.parse_args(argv)
    try:
        overrides = _parse_overrides(args.set)
    except ValueError as exc:
        parser.error(str(exc))
    try:
        scorer, ablation = run_lockstep(args.duration, overrides, args.scenario, args.seed, args.abl1)
    except CannotStart as exc:  # refused before anything ran: a user's error, not a traceback
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    vision = scorer.vision_summary()
    for name in (
        "iou_gmm_mean",
        "iou_baseline_mean",
        "iou_gmm_at_step_20_online",
        "friction_error_confident",
        "friction_appearance_floor",
    ):
        print(f"{name:32s} {vision[name]}")
    for name, value in (ablation.summary() if ablation else {}).items():
        print(f"abl1 {name:27s} {value}")
    print("step  frames  IoU GMM  IoU WVN")
    by_step = defaultdict(list)
    for f in scorer.trained_frames():
        by_step[min(f.training_step // 10 * 10, 100)].append(f)
    for step, frames in sorted(by_step.items()):
        gmm, wvn = finite_mean(f.iou_gmm for f in frames), finite_mean(f.iou_baseline for f in frames)
        print(f"{step:4d}  {len(frames):6d}  {gmm:7.3f}  {wvn:7.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
