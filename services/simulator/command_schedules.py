"""What the robot is told to do when no operator overrides it: random, scripted, or a path."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# What the A1 controller can be asked for (vx, vy in m/s, yaw rate in rad/s); beyond this it
# falls, so the simulator refuses such commands, and `ptp command` before sending them.
COMMAND_LIMITS = (1.3, 0.6, 1.0)


def beyond_the_limits(vx: float, vy: float, yaw_rate: float) -> str | None:
    """What of a command is beyond COMMAND_LIMITS, said in a phrase; None for one the robot can do."""
    for name, value, limit, unit in zip(
        ("vx", "vy", "yaw_rate"), (vx, vy, yaw_rate), COMMAND_LIMITS, ("m/s", "m/s", "rad/s"), strict=True
    ):
        if abs(value) > limit:
            return f"{name} {value} is beyond what the simulator's robot can do (|{name}| <= {limit} {unit})"
    return None


@dataclass(frozen=True)
class CommandRanges:
    """Uniform sampling ranges of the decoder's training data (paper Sec. IV-A: vx and vy within
    +-1.3 m/s, yaw rate within +-0.3 rad/s, for ANYmal D under its learned policy). For the A1's
    scripted trot, vx and vy keep within about 3/4 and 5/6 of what it can be asked for before it
    falls (COMMAND_LIMITS: 1.3, 0.6 m/s), so that episodes are walking, not falls;
    the yaw rate is the paper's. The missions' own commands keep within them too."""

    vx: tuple[float, float] = (-1.0, 1.0)
    vy: tuple[float, float] = (-0.5, 0.5)
    yaw_rate: tuple[float, float] = (-0.3, 0.3)
    hold_s: tuple[float, float] = (2.0, 6.0)


class RandomCommands:
    """Uniformly sampled commands, each held for a random duration."""

    def __init__(self, rng: np.random.Generator, ranges: CommandRanges | None = None):
        self.rng = rng
        self.ranges = ranges or CommandRanges()
        self._until = -1.0
        self._command = np.zeros(3)

    def __call__(self, t: float, position: np.ndarray, yaw: float) -> np.ndarray:
        if t >= self._until:
            r = self.ranges
            self._command = np.array([self.rng.uniform(*r.vx), self.rng.uniform(*r.vy), self.rng.uniform(*r.yaw_rate)])
            self._until = t + self.rng.uniform(*r.hold_s)
        return self._command


class ShuttleCommands:
    """Walk facing +x between x positions in turn (forwards or backwards), pausing at each.

    Small heading and lateral corrections keep the robot on the line y = `line_y`, as an
    operator would steer it; the open-loop gait drifts otherwise.
    """

    def __init__(self, stops: list[float], speed: float, pause_s: float = 2.0, line_y: float = 0.0):
        self.stops = stops
        self.speed = speed
        self.pause_s = pause_s
        self.line_y = line_y
        self._next = 0
        self._paused_until = pause_s

    def __call__(self, t: float, position: np.ndarray, yaw: float) -> np.ndarray:
        dx = self.stops[self._next] - position[0]
        if t >= self._paused_until and abs(dx) < 0.05:
            self._next = (self._next + 1) % len(self.stops)
            self._paused_until = t + self.pause_s
        vx = 0.0 if t < self._paused_until else float(np.clip(1.5 * dx, -self.speed, self.speed))
        heading_error = (yaw + np.pi) % (2 * np.pi) - np.pi
        vy = float(np.clip(-1.0 * (position[1] - self.line_y), -0.2, 0.2))
        return np.array([vx, vy, float(np.clip(-1.0 * heading_error, -0.3, 0.3))])


class PathFollower:
    """Pure pursuit around a closed polyline at a forward speed, turning within the yaw-rate limit."""

    # Within the decoder's training range (0.4 turned the outdoor loop's corners above it, on a
    # fifth of its steps); at 0.3 the feet still keep within 0.43 m of the loop.
    def __init__(
        self,
        waypoints: np.ndarray,
        speed: float,
        lookahead: float = 1.0,
        max_yaw_rate: float = CommandRanges.yaw_rate[1],
    ):
        self.waypoints = np.asarray(waypoints, dtype=float)
        self.speed = speed
        self.lookahead = lookahead
        self.max_yaw_rate = max_yaw_rate
        dense = []
        for a, b in zip(self.waypoints, np.roll(self.waypoints, -1, axis=0), strict=True):
            n = max(int(np.linalg.norm(b - a) / 0.05), 1)
            dense.append(a + (b - a) * np.linspace(0, 1, n, endpoint=False)[:, None])
        self.path = np.concatenate(dense)

    def __call__(self, t: float, position: np.ndarray, yaw: float) -> np.ndarray:
        nearest = int(np.argmin(np.linalg.norm(self.path - position[:2], axis=1)))
        ahead = int(round(self.lookahead / 0.05))
        target = self.path[(nearest + ahead) % len(self.path)]
        bearing = np.arctan2(target[1] - position[1], target[0] - position[0])
        error = (bearing - yaw + np.pi) % (2 * np.pi) - np.pi
        yaw_rate = float(np.clip(1.5 * error, -self.max_yaw_rate, self.max_yaw_rate))
        # Slow down in sharp turns so the turn radius stays small.
        vx = self.speed * float(np.clip(1.0 - abs(error) / 1.2, 0.3, 1.0))
        return np.array([vx, 0.0, yaw_rate])
