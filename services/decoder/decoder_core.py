"""The decoder service's core: proprioception + height samples in, per-foot estimates and
foothold labels out, every 50 Hz control step.

Proprioception and height samples of one control step carry the same stamp and are paired by
it; each robot has its own rolling window. Estimates are published every step (``valid`` only
once the window is full enough) and foothold labels for feet in stable contact.

The twin runs either compiled (:class:`StreamingTwin`: each robot's window kept as the networks'
input projections, the default) or as the torch batch model on the padded window (the reference);
both give the batch model's output on the same window.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from proto import topics
from proto.messages import CONTROL_PERIOD_NS, DecoderEstimate, FootholdLabel, HeightSamples, Proprioception
from services.decoder import stable_contact
from services.decoder.history_window import Admit, HistoryWindow, Step
from services.decoder.observation import live_fields, observation
from services.decoder.stable_contact import StableContactFilter
from services.decoder.streaming_twin import StreamingTwin, TwinStream
from services.decoder.twin_estimator import TwinEstimate, TwinEstimator
from shared.rate_limited_log import RateLimitedLog
from shared.service_core import Envelope, HeaderFactory, ServiceCore, started_over

log = logging.getLogger(__name__)

# How far a live height sample may lie from its trained offset: float32 rounding, not a new layout.
PATTERN_TOLERANCE_M = 1e-4


@dataclass(frozen=True)
class CoreParams:
    period_ns: int = CONTROL_PERIOD_NS
    gap_factor: float = 1.5
    min_valid_steps: int = 50
    contact_window: int = stable_contact.WINDOW
    contact_min: int = stable_contact.MIN_IN
    label_period_steps: int = 5
    foot_radius_m: float = 0.02
    max_pending: int = 8  # unpaired stamps kept per robot and kind
    max_robots: int = 64  # robots with a window; a newcomer beyond them takes the least recent one's place...
    # ...only if that one has gone unheard for this many control steps of a full fleet (two messages
    # per robot each) of the kept robots' messages, or no kept robot has been heard for as many messages
    # at all; otherwise the newcomer is refused, so one robot too many cannot thrash every window, and
    # a flood of new names cannot push out robots still heard.
    evict_after_steps: float = 4.0

    @property
    def evict_after_messages(self) -> int:
        return int(2 * self.max_robots * self.evict_after_steps)

    def valid_from(self, history: int) -> int:
        """Steps since its segment began from which a window's estimate is published as valid."""
        return min(self.min_valid_steps, history)


@dataclass
class _Robot:
    window: HistoryWindow
    contacts: StableContactFilter
    stream: TwinStream | None  # the compiled twin's copy of the window; None with the torch twin
    proprio: dict[int, Proprioception] = field(default_factory=dict)
    heights: dict[int, HeightSamples] = field(default_factory=dict)
    heard_at: int = 0  # the count of kept robots' messages when this robot was last heard
    # The newest height samples not newer than the window: a relaunched source's first ones, if its
    # first proprioception (a segment start, behind the window) follows at their stamp.
    behind: HeightSamples | None = None


class DecoderCore(ServiceCore):
    name = "decoder"

    def __init__(self, estimator: StreamingTwin | TwinEstimator, params: CoreParams = CoreParams()):
        if params.contact_min > min(params.contact_window, estimator.history):
            raise ValueError(
                f"contact_min {params.contact_min} exceeds the contact window ({params.contact_window} steps, "
                f"at most the {estimator.history}-step history): no foot would ever be in stable contact"
            )
        self.estimator = estimator
        self.params = params
        # The pattern the networks were trained on (None: not recorded, only the sample count is
        # checked), and the last pattern bytes found equal to it, so each step compares bytes.
        self.height_pattern = estimator.height_pattern
        self._pattern_seen = None if self.height_pattern is None else self.height_pattern.tobytes()
        self.headers = HeaderFactory(self.name)
        self.robots: dict[str, _Robot] = {}
        # Clocks of robot idleness, the same in a replay: the kept robots' messages (refused
        # newcomers' messages do not age the kept robots), and the messages since the last of them.
        self._kept_messages = 0
        self._since_kept = 0
        # A flood of one kind of bad input (a fast replay, a wrong height pattern) logs a line every 5 s:
        # per robot about its input, per reason about robots refused or evicted (names are unbounded).
        self._log = RateLimitedLog(log)
        self.counts = {
            "steps": 0,
            "resets": 0,
            "segment_starts": 0,
            "robot_restarts": 0,
            "stale": 0,
            "unpaired_dropped": 0,
            "bad_input": 0,
            "labels": 0,
            "robots_evicted": 0,
            "robots_refused": 0,
        }

    def _admit_robot(self, robot: str) -> _Robot | None:
        """The robot's state, a newcomer admitted (evicting the robot unheard the longest when every
        place is taken); None for a newcomer refused because every kept robot is still heard."""
        r = self.robots.get(robot)
        if r is None:
            if len(self.robots) >= self.params.max_robots:
                idle, least_recent = min(self.robots.items(), key=lambda item: item[1].heard_at)
                limit = self.params.evict_after_messages
                outlived = self._kept_messages - least_recent.heard_at > limit
                if not outlived and self._since_kept <= limit:
                    self.counts["robots_refused"] += 1
                    self._log.warning(
                        "robot refused",
                        f"{robot}: {self.params.max_robots} robots are kept and all still heard: its messages dropped",
                    )
                    return None
                self._drop(idle)
                self.counts["robots_evicted"] += 1
                self._log.warning("robot evicted", f"{robot}: {idle}, unheard the longest, evicted for it")
            p = self.params
            r = self.robots[robot] = _Robot(
                HistoryWindow(self.estimator.history, p.period_ns, p.gap_factor),
                StableContactFilter(p.contact_window, p.contact_min, p.label_period_steps),
                self.estimator.stream() if isinstance(self.estimator, StreamingTwin) else None,
            )
        return r

    def _heard(self, r: _Robot) -> None:
        self._kept_messages += 1
        self._since_kept = 0
        r.heard_at = self._kept_messages

    def _drop(self, robot: str) -> None:
        """Forget a robot's state and its sequence counts: if it comes back, it starts afresh."""
        del self.robots[robot]
        self.headers.forget(robot)
        self._log.forget_source(robot)

    def source_restarted(self, envelope: Envelope) -> None:
        r = self.robots.get(envelope.robot)
        newest = r.window.newest_stamp_ns if r is not None else None
        stamp = envelope.message.header.stamp_ns
        # Told per input key; the robot's state decides. Its other input may have started over
        # first (the state already follows), or a stray far-future stamp moved only the key's clock.
        if not started_over(newest, stamp):
            return
        self._restart(envelope.robot)

    def _restart(self, robot: str) -> None:
        self.counts["robot_restarts"] += 1
        log.info("%s: its window starts over", robot)
        self._drop(robot)

    def step(self, envelope: Envelope) -> list[Envelope]:
        msg = envelope.message
        self._since_kept += 1
        r = self._admit_robot(envelope.robot)
        if r is None:
            return []
        stamp = msg.header.stamp_ns
        newest = r.window.newest_stamp_ns
        if newest is not None and stamp < newest and isinstance(msg, Proprioception) and msg.segment_start:
            # A source's first step, behind the window: it started over, but too soon after its
            # start to tell (STREAM_RESTART_NS). Appended, the new run's steps would join the old
            # run's window once their stamps passed its newest. Its first heights may have come first.
            held = r.behind
            self._restart(envelope.robot)
            r, newest = self._admit_robot(envelope.robot), None
            if held is not None and held.header.stamp_ns == stamp:
                r.heights[stamp] = held
        self._heard(r)
        if newest is not None and stamp <= newest:
            if isinstance(msg, HeightSamples):
                r.behind = msg
            self.counts["stale"] += 1
            self._log.warning(
                ("stale", envelope.robot),
                f"{envelope.robot}: {envelope.topic.name} at {stamp} ns is not newer than the window "
                f"({newest} ns): dropped",
            )
            return []
        pending = r.proprio if isinstance(msg, Proprioception) else r.heights
        pending[stamp] = msg
        if stamp not in r.proprio or stamp not in r.heights:
            self._bound_pending(envelope.robot, r, stamp)
            return []
        proprio, heights = r.proprio.pop(stamp), r.heights.pop(stamp)
        # A completed pair makes every older unpaired message late for good.
        for d in (r.proprio, r.heights):
            for s in [s for s in d if s < stamp]:
                del d[s]
                self.counts["unpaired_dropped"] += 1
        return self._process(envelope.robot, r, proprio, heights)

    def _bound_pending(self, robot: str, r: _Robot, stamp: int) -> None:
        for d in (r.proprio, r.heights):
            while len(d) > self.params.max_pending:
                # The one farthest from now: the oldest in a stream that lost a partner, but a stray
                # far-future stamp rather than the stream's own messages.
                del d[max(d, key=lambda s: abs(s - stamp))]
                self.counts["unpaired_dropped"] += 1
                self._log.warning(
                    ("pending overflow", robot),
                    f"{robot}: message without its pair dropped (pending > {self.params.max_pending})",
                )

    def _process(self, robot: str, r: _Robot, proprio: Proprioception, heights: HeightSamples) -> list[Envelope]:
        o_p, o_g = observation(live_fields(proprio, heights))
        stamp = proprio.header.stamp_ns
        why = self._unlike_training(heights, o_g.shape[-1])
        if why:
            self.counts["bad_input"] += 1
            self._log.warning(("height samples", robot), f"{robot}: {why}: step dropped")
            return []
        step = Step(stamp, o_p, o_g, np.asarray(proprio.foot_contact, dtype=bool))
        admitted = r.window.admit(step, new_segment=proprio.segment_start)
        if admitted is Admit.RESET:
            r.contacts.reset()
            if proprio.segment_start:  # expected: a simulated fall or relocation
                self.counts["segment_starts"] += 1
                log.debug("%s: placed anew at %d ns: history window restarted", robot, stamp)
            else:
                self.counts["resets"] += 1
                self._log.warning(
                    ("gap", robot), f"{robot}: gap in the input stream before {stamp} ns: history window reset"
                )
        self.counts["steps"] += 1
        est = self._estimate(r, admitted, o_p, o_g)
        valid = len(r.window) >= self.params.valid_from(r.window.history)
        out = [
            Envelope(
                topics.DECODER_ESTIMATE,
                robot,
                DecoderEstimate(
                    header=self.headers.make(topics.DECODER_ESTIMATE, stamp, proprio.header.frame_id, robot=robot),
                    friction=est.friction[0].tolist(),
                    stiffness=est.stiffness[0].tolist(),
                    valid=valid,
                    gate_friction=est.gate_friction[0].tolist(),
                    gate_stiffness=est.gate_stiffness[0].tolist(),
                ),
            )
        ]
        due = r.contacts.update(r.window.contacts(self.params.contact_window))
        if not valid:
            return out
        for foot in np.flatnonzero(due):
            out.append(
                Envelope(
                    topics.FOOTHOLD,
                    robot,
                    FootholdLabel(
                        header=self.headers.make(topics.FOOTHOLD, stamp, proprio.header.frame_id, robot=robot),
                        foot=int(foot),
                        position_world=[float(x) for x in proprio.foot_position_world[foot]],
                        friction=float(est.friction[0, foot]),
                        stiffness=float(est.stiffness[0, foot]),
                        radius=self.params.foot_radius_m,
                    ),
                )
            )
            self.counts["labels"] += 1
        return out

    def _unlike_training(self, heights: HeightSamples, samples: int) -> str:
        """Why these height samples are not what the networks were trained on; '' if they are."""
        if samples != self.estimator.extero_dim:
            return f"{samples} height samples, the decoder was trained on {self.estimator.extero_dim}"
        if self.height_pattern is None or heights.pattern_xy.data == self._pattern_seen:
            return ""
        pattern, trained = heights.pattern_xy.to_numpy(), self.height_pattern
        if pattern.shape != trained.shape:
            return f"a height pattern of shape {pattern.shape}, the decoder was trained on {trained.shape}"
        apart = float(np.abs(pattern - trained).max())
        if apart > PATTERN_TOLERANCE_M:
            return f"height samples up to {apart:.3f} m from where the decoder was trained to read them"
        self._pattern_seen = heights.pattern_xy.data
        return ""

    def _estimate(self, r: _Robot, admitted: Admit, o_p: np.ndarray, o_g: np.ndarray) -> TwinEstimate:
        """The twin on the window that now ends with (o_p, o_g)."""
        if r.stream is None:
            window_p, window_g, valid_mask = r.window.arrays()
            return self.estimator.estimate(window_p[None], window_g[None], valid_mask[None])
        if admitted is Admit.RESET:
            r.stream.reset()
        r.stream.push(o_p, o_g)
        return r.stream.estimate()

    def state(self) -> str:
        return "running" if self.counts["steps"] else "waiting"

    def status_detail(self) -> dict[str, float | int | str]:
        detail: dict[str, float | int | str] = dict(self.counts)
        detail["robots"] = len(self.robots)
        return detail
