"""`make demo`: the whole stack over real Zenoh, one mission, scored against ground truth.

Every service runs as its own process (the launcher, loopback peers, no router). The mission
runs in real time; progress is printed while it runs; a report (markdown, JSON, PNGs) goes to
the run folder at the end.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
import traceback
from collections import defaultdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

import numpy as np

from evaluation import run_folder
from evaluation.confidence_ablation import AblationCurve, run_confidence_ablation
from evaluation.mission_scorer import MissionScorer, finite_mean
from proto import keys
from proto import topics as t
from proto.topics import Topic
from services.simulator.scenarios import SCENARIOS
from shared import service_logging
from shared.argument_types import bounded
from shared.codec import DecodeError, decode_envelope
from shared.healthcheck import shared_settings_of
from shared.launcher import Launcher, PortTaken
from shared.project_root import ROOT
from shared.service_core import started_over
from shared.service_table import EXIT_CANNOT_START, SERVICES
from shared.zenoh_bus import ZenohBus
from shared.zenoh_config import build_config

SCORED_TOPICS: tuple[Topic, ...] = (
    t.PROPRIOCEPTION,
    t.GT_FEET,
    t.DECODER_ESTIMATE,
    t.FOOTHOLD,
    t.CAMERA,
    t.GT_IMAGE,
    t.DENSE_PREDICTION,
    t.WEIGHTS,
    t.TRAINING_STATS,
    t.GRAPH_STATS,
)
# What each service's rate is judged by: the topic it produces at its table rate. Self-supervision
# has none (graph statistics follow each input, footholds included), so its rate is not judged.
RATE_TOPIC = {s.name: s.rate_topic for s in SERVICES if s.rate_topic is not None}
# Why a mission ended, as the report's `stopped`, for code to branch on (stages_ruled_out);
# `stopped_because` says it for people, with its details.
StopCode = Literal["duration", "wall_clock_limit", "simulator_restarted", "cannot_start", "interrupted"]


class MissionObserver:
    """Feeds the scorer from the bus, and measures rates and latencies by wall arrival time."""

    def __init__(self, bus, scorer: MissionScorer):
        self.scorer = scorer
        self.lock = threading.Lock()
        self.arrivals: dict[str, list[float]] = defaultdict(list)
        self.sent_at: dict[tuple[str, int], float] = {}
        self.latency_ms: dict[str, list[float]] = defaultdict(list)
        self.sim_time_s = 0.0
        # Set when the simulator starts over (a restarted process: stamps and frame seqs from 0):
        # scores keyed by stamp and seq would mix the two runs, so scoring ends there.
        self.simulator_restarted_at_s: float | None = None
        self.last_proprioception_at: float | None = None  # wall time: rates end there on a restart
        self.rejected = 0
        self._subs = [bus.subscribe(keys.pattern(topic), self._callback(topic)) for topic in SCORED_TOPICS]
        self._subs.append(bus.subscribe(keys.status_pattern(), self._on_status))

    def _callback(self, topic: Topic):
        def on_sample(key, frame):
            now = time.monotonic()
            try:
                envelope = decode_envelope(key, frame)
            except DecodeError:
                self.rejected += 1
                return
            msg = envelope.message
            with self.lock:
                if envelope.robot != self.scorer.robot:  # another robot's clock, rates and restarts are its own
                    self.scorer.other_robots.add(envelope.robot)
                    return
                stamp = msg.header.stamp_ns
                if topic is t.PROPRIOCEPTION and started_over(round(self.sim_time_s * 1e9), stamp):
                    self.simulator_restarted_at_s = self.sim_time_s
                if self.simulator_restarted_at_s is not None:
                    return
                self.arrivals[topic.name].append(now)
                if topic in (t.PROPRIOCEPTION, t.CAMERA):
                    self.sent_at[(topic.name, msg.header.seq if topic is t.CAMERA else stamp)] = now
                    self.sim_time_s = max(self.sim_time_s, stamp / 1e9)
                    if topic is t.PROPRIOCEPTION:
                        self.last_proprioception_at = now
                elif topic is t.DECODER_ESTIMATE:
                    self._latency("decoder", (t.PROPRIOCEPTION.name, stamp), now)
                elif topic is t.DENSE_PREDICTION:
                    self._latency("inference", (t.CAMERA.name, msg.frame_seq), now)
                if len(self.sent_at) > 4096:
                    for k in list(self.sent_at)[:2048]:
                        del self.sent_at[k]
                self.scorer.observe(envelope)

        return on_sample

    def _latency(self, service: str, source_key, now: float) -> None:
        sent = self.sent_at.pop(source_key, None)
        if sent is not None:
            self.latency_ms[service].append(1e3 * (now - sent))

    def _on_status(self, key, frame):
        try:
            envelope = decode_envelope(key, frame)
        except DecodeError:
            return
        with self.lock:
            self.scorer.observe(envelope)

    def rates_over_mission(self, start: float, end: float) -> dict[str, float]:
        with self.lock:
            return {
                service: sum(1 for a in self.arrivals[topic.name] if start <= a <= end) / max(end - start, 1e-9)
                for service, topic in RATE_TOPIC.items()
            }

    def close(self) -> None:
        for s in self._subs:
            s.close()


def progress_line(obs: MissionObserver, wall_s: float) -> str:
    s = obs.scorer
    with obs.lock:
        recent = s.trained_frames()[-10:]
        iou = finite_mean(f.iou_gmm for f in recent)
        fric = np.nanmean([f.friction_error for f in recent]) if recent else float("nan")
        step = s.training[-1].step if s.training else 0
        mae = s.decoder_mae()
        nodes = s.graph.node_count if s.graph else 0
        sup = s.graph.supervised_node_count if s.graph else 0
        states = " ".join(f"{n}:{st.state}/{st.output_hz:.0f}Hz" for n, st in sorted(s.status.items()))
    dec = f"{mae['friction']['overall']:.3f}/{mae['stiffness']['overall']:.2f}" if "friction" in mae else "-"
    return (
        f"[wall {wall_s:5.0f}s sim {obs.sim_time_s:6.1f}s] step {step:4d}  graph {sup}/{nodes} nodes  "
        f"footholds {s.footholds}  decoder MAE f/s {dec}  IoU(last10) {iou:.2f}  fric err {fric:.3f}  | {states}"
    )


def run_mission(
    out: Path,
    *,
    duration_s: float,
    scenario: str = "outdoor",
    seed: int = 0,
    progress_every_s: float = 10.0,
) -> tuple[MissionScorer, dict]:
    """Run the stack until `duration_s` of simulated time; returns the scorer and run facts.
    FileExistsError if `out` holds a mission already: its store and checkpoint would be resumed;
    PortTaken if a running stack holds the services' ports. Either before anything is written."""
    held = [p for p in (run_folder.graph_store(out), run_folder.trainer_checkpoint(out)) if p.exists()]
    if held:
        raise FileExistsError(f"{out} holds a mission already ({', '.join(map(str, held))}): choose another run folder")
    env = {
        "PTP_SIMULATOR_SCENARIO": scenario,
        "PTP_SIMULATOR_SEED": str(seed),
        # A fresh Mission Graph and trainer per run: a demo must not start from an old mission.
        "PTP_SELF_SUPERVISION_STORE_PATH": str(run_folder.graph_store(out)),
        "PTP_TRAINER_CHECKPOINT_PATH": str(run_folder.trainer_checkpoint(out)),
    }
    # The robot the launched simulator runs: its settings as it reads them (the environment's robot).
    scorer = MissionScorer(robot=shared_settings_of("simulator").robot)
    launcher = Launcher(env=env, log_dir=out / "logs")  # refuses ports a running stack holds
    out.mkdir(parents=True, exist_ok=True)
    bus = ZenohBus(build_config())
    observer = MissionObserver(bus, scorer)
    launcher_thread = launcher.start()
    wall_start = time.monotonic()
    mission_start = None
    deadline = wall_start + 120.0 + 2.0 * duration_s  # generous: start-up, model loading
    next_progress = wall_start + progress_every_s
    stopped: StopCode = "duration"
    stopped_because = f"the mission's {duration_s:.0f} s"
    try:
        while observer.sim_time_s < duration_s:
            now = time.monotonic()
            if mission_start is None and observer.sim_time_s > 0:
                mission_start = now
            if now > deadline:
                stopped, stopped_because = "wall_clock_limit", f"the wall-clock limit ({deadline - wall_start:.0f} s)"
                break
            if observer.simulator_restarted_at_s is not None:
                stopped, stopped_because = (
                    "simulator_restarted",
                    (
                        f"the simulator started over at {observer.simulator_restarted_at_s:.1f} s: "
                        "the report scores the mission up to there"
                    ),
                )
                break
            if launcher.given_up():
                names = ", ".join(launcher.given_up())
                stopped, stopped_because = "cannot_start", f"{names} cannot start (their logs in `logs/` say why)"
                break
            if now >= next_progress:
                print(progress_line(observer, now - wall_start), flush=True)
                next_progress += progress_every_s
            time.sleep(0.2)
    except KeyboardInterrupt:  # the mission so far is still reported
        stopped, stopped_because = "interrupted", "interrupted (Ctrl-C)"
    finally:
        wall_end = time.monotonic()
        launcher.request_stop()
        launcher_thread.join()  # its run() stops the services on its way out
        observer.close()
        bus.close()
    if stopped != "duration":
        print(f"mission stopped: {stopped_because} (logs in {out / 'logs'})", file=sys.stderr)
    mission_start = mission_start or wall_end
    # A simulator that started over was scored up to its last step, so its rates end there too.
    scored_until = wall_end
    if observer.simulator_restarted_at_s is not None and observer.last_proprioception_at is not None:
        scored_until = observer.last_proprioception_at
    facts = {
        "scenario": scenario,
        "seed": seed,
        "stopped": stopped,
        "stopped_because": stopped_because,
        "sim_seconds": observer.sim_time_s,
        "wall_seconds": scored_until - mission_start,
        "real_time_factor": observer.sim_time_s / max(scored_until - mission_start, 1e-9),
        "rates_hz": observer.rates_over_mission(mission_start + 5.0, scored_until),
        "rate_targets_hz": {s.name: s.rate_hz for s in SERVICES},
        "latency_ms": {
            k: {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95))}
            for k, v in observer.latency_ms.items()
            if v
        },
        "restarts": {p.spec.name: p.restarts for p in launcher.processes},
        "cannot_start": launcher.given_up(),
        "simulator_restarted_at_s": observer.simulator_restarted_at_s,
        "rejected_by_observer": observer.rejected,
        "service_status": {n: st.model_dump(mode="json") for n, st in scorer.status.items()},
    }
    return scorer, facts


def confidence_ablation(out: Path, scorer: MissionScorer) -> AblationCurve | None:
    """Figure `abl1` on the graph the mission left; the dataset's material maps are saved in the
    run folder so `python -m evaluation.confidence_ablation <run>` can repeat it."""
    store = run_folder.graph_store(out)
    if not store.exists() or not scorer.visited:
        print("no Mission Graph or no material stood on: skipping the abl1 ablation", file=sys.stderr)
        return None
    # Saved first, every frame's map kept: a rerun (or the debugging of a failed run) splits the
    # nodes again, and takes the truth's materials from the training ones.
    run_folder.save_material_maps(out, scorer.material_maps, scorer.visited)
    print("abl1: a fresh visual network trained on the mission's graph, IoU per learning step", flush=True)
    return run_confidence_ablation(store, scorer.material_maps, set(scorer.visited))


def after_the_mission(name: str, stage, failed: dict[str, str]):
    """An evaluation stage after the mission: a failure is reported (and in the report), not
    allowed to lose the mission's scores."""
    try:
        return stage()
    except Exception as exc:  # whatever it is, the report is still written
        failed[name] = f"{type(exc).__name__}: {exc}"[:500]
        print(f"{name} failed, the report is written without it:\n{traceback.format_exc()}", file=sys.stderr)
        return None


def stages_ruled_out(facts: dict) -> dict[str, str]:
    """The stages after the mission that the way it ended rules out, each with why."""
    if facts["stopped"] == "interrupted":  # the user wants it over: the mission so far, not the long stages
        return {"abl1": "interrupted", "decoder scenarios": "interrupted"}
    if facts["stopped"] == "cannot_start":  # its settings or files need mending first: report what ran, at once
        return {"abl1": "a service cannot start", "decoder scenarios": "a service cannot start"}
    if facts["simulator_restarted_at_s"] is not None:  # abl1 reads truth by seq, which both runs used
        return {"abl1": "the simulator started over: the Mission Graph mixes both runs"}
    return {}


def argument_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="make demo", description=__doc__)
    parser.add_argument(
        "--duration", type=bounded(0, above=True), default=180.0, help="simulated seconds of the mission"
    )
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), default="outdoor", help="the simulator's mission")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="run folder (default runs/<UTC time>)")
    parser.add_argument("--no-scenarios", action="store_true", help="skip the whiteboard and foam decoder scenarios")
    return parser


def main(argv=None) -> int:
    parser = argument_parser()
    args = parser.parse_args(argv)
    service_logging.configure("demo")
    out = args.out or ROOT / "runs" / datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    print(f"ptp demo: {args.scenario} mission for {args.duration:.0f} s of simulated time; report in {out}", flush=True)
    try:
        scorer, facts = run_mission(out, duration_s=args.duration, scenario=args.scenario, seed=args.seed)
    except FileExistsError as exc:
        parser.error(str(exc))
    except PortTaken as exc:
        print(f"make demo: cannot start: {exc}", file=sys.stderr)
        return EXIT_CANNOT_START
    failed = facts["stages_failed"] = stages_ruled_out(facts)
    ablation = None
    if "abl1" not in failed:
        ablation = after_the_mission("abl1", lambda: confidence_ablation(out, scorer), failed)
    scenarios = None
    if not args.no_scenarios and "decoder scenarios" not in failed:
        from evaluation.decoder_scenarios import run_decoder_scenarios

        print(
            "decoder scenarios: whiteboard and foam (simulated by the episode recorder, estimated by the shipped networks)",
            flush=True,
        )
        scenarios = after_the_mission("decoder scenarios", lambda: run_decoder_scenarios(out), failed)
    from evaluation.mission_report import write_report

    report = write_report(out, scorer, facts, scenarios, ablation)
    print(json.dumps(report["targets"], indent=1))
    print(f"report: {out / 'report.md'}")
    return EXIT_CANNOT_START if facts["stopped"] == "cannot_start" else 0


if __name__ == "__main__":
    sys.exit(main())
