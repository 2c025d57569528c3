"""The simulator service's core: one 20 ms control step per tick, published as a robot would.

Every tick: proprioception, height samples, pose and ground truth under the feet. At the
camera rate: an onboard frame (the robot's own body hidden) with intrinsics and the
camera-to-world transform at capture, and per-pixel ground truth from the segmentation.
Stamps are simulation time. Operator velocity commands override the scenario's schedule until a
release hands the robot back to it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from proto import topics
from proto.arrays import NDArray
from proto.messages import (
    CameraFrame,
    CameraModel,
    CommandRelease,
    GroundTruthFeet,
    GroundTruthImage,
    HeightSamples,
    Pose,
    Proprioception,
    RobotPose,
    VelocityCommand,
)
from services.simulator import onboard_camera
from services.simulator.command_schedules import beyond_the_limits
from services.simulator.simulation import CONTROL_DT, Simulation, StepResult
from shared.service_core import Envelope, HeaderFactory, ServiceCore

log = logging.getLogger(__name__)


CONTROL_HZ = 1.0 / CONTROL_DT


def camera_steps(rate_hz: float) -> int:
    """Control steps between frames at `rate_hz`, which must be the control rate over a whole
    number of steps: any other rate would be rounded to one, without a word."""
    steps = CONTROL_HZ / rate_hz
    whole = max(1, round(steps))
    if abs(steps - whole) > 1e-9 * steps:
        lower, upper = max(1, math.floor(steps)), math.ceil(steps)
        nearest = ", ".join(f"{CONTROL_HZ / n:.10g} Hz" for n in dict.fromkeys((lower, upper)))
        raise ValueError(
            f"camera rate {rate_hz:g} Hz is not the {CONTROL_HZ:g} Hz control rate over a whole number of "
            f"steps; nearest valid rates: {nearest}"
        )
    return whole


@dataclass(frozen=True)
class CameraSettings:
    enabled: bool = True
    rate_hz: float = 5.0
    width: int = 224
    height: int = 224
    depth: bool = True


class SimulatorCore(ServiceCore):
    name = "simulator"

    def __init__(self, simulation: Simulation, robot: str, camera: CameraSettings = CameraSettings()):
        if camera.enabled and not simulation.terrain.visual:
            raise ValueError("the camera needs a Simulation built with visual=True: its terrain has no textures")
        self.sim = simulation
        self.robot = robot
        self.camera = camera
        self.headers = HeaderFactory(self.name)
        self.override: np.ndarray | None = None
        self.commands_received = 0
        self.commands_rejected = 0
        self.frames = 0
        self.frames_skipped = 0
        self._camera_every = camera_steps(camera.rate_hz) if camera.enabled else 0

    def step(self, envelope: Envelope) -> list[Envelope]:
        msg = envelope.message
        if isinstance(msg, CommandRelease):
            if self.override is not None:
                log.info("operator override released: back to the %s schedule", self.sim.scenario.name)
            self.override = None
            return []
        if not isinstance(msg, VelocityCommand):
            raise TypeError(f"simulator reads velocity commands and their release only, got {type(msg).__name__}")
        command = np.array([msg.vx, msg.vy, msg.yaw_rate])
        why = beyond_the_limits(msg.vx, msg.vy, msg.yaw_rate)
        if why is not None:
            self.commands_rejected += 1
            log.warning("rejected velocity command: %s; keeping the previous command", why)
            return []
        self.commands_received += 1
        if self.override is None:  # a teleop's stream of commands: its start, not every one
            log.info("operator override: vx=%.2f, vy=%.2f, yaw_rate=%.2f until released", *command)
        self.override = command
        return []

    def tick(self) -> list[Envelope]:
        r = self.sim.step(self.override)
        out = self._control_step_messages(r)
        if self._camera_every and (self.sim.steps - 1) % self._camera_every == 0:
            # A capture now would see the restart pose under this step's stamp and pose: skipped.
            if self.sim.restarted:
                self.frames_skipped += 1
            else:
                out += self._camera_messages(r)
        return out

    def _envelope(self, topic, message_type, stamp_ns: int, **fields) -> Envelope:
        header = self.headers.make(topic, stamp_ns, self.sim.scenario.world_frame)
        return Envelope(topic, self.robot, message_type(header=header, **fields))

    def _control_step_messages(self, r: StepResult) -> list[Envelope]:
        f = r.proprioception_fields()
        proprio = {k: [bool(x) for x in v] if k == "foot_contact" else np.asarray(v).tolist() for k, v in f.items()}
        st = r.state
        return [
            self._envelope(topics.PROPRIOCEPTION, Proprioception, r.stamp_ns, **proprio),
            self._envelope(
                topics.HEIGHT_SAMPLES,
                HeightSamples,
                r.stamp_ns,
                heights=NDArray.from_numpy(r.heights),
                pattern_xy=NDArray.from_numpy(self.sim.heights.pattern),
            ),
            self._envelope(
                topics.POSE,
                RobotPose,
                r.stamp_ns,
                pose=_pose(st.position, st.orientation_xyzw),
                linear_velocity_world=st.linear_velocity_world.tolist(),
            ),
            self._envelope(
                topics.GT_FEET,
                GroundTruthFeet,
                r.stamp_ns,
                friction=r.gt_friction.tolist(),
                stiffness=r.gt_stiffness.tolist(),
                material_id=r.gt_material.tolist(),
            ),
        ]

    def _camera_messages(self, r: StepResult) -> list[Envelope]:
        c = self.camera
        cap = self.sim.capture(c.width, c.height)
        model = camera_model(cap)
        frame = self._envelope(
            topics.CAMERA,
            CameraFrame,
            r.stamp_ns,
            image=NDArray.from_numpy(cap.rgb),
            depth=NDArray.from_numpy(cap.depth) if c.depth else None,
            camera=model,
            pose=_pose(r.state.position, r.state.orientation_xyzw),
        )
        friction, stiffness, material = self.sim.terrain.labels_of_bodies(cap.body_ids)
        truth = self._envelope(
            topics.GT_IMAGE,
            GroundTruthImage,
            r.stamp_ns,
            frame_seq=frame.message.header.seq,
            friction=NDArray.from_numpy(friction),
            stiffness=NDArray.from_numpy(stiffness),
            material_id=NDArray.from_numpy(material),
        )
        self.frames += 1
        return [frame, truth]

    def status_detail(self) -> dict[str, float | int | str]:
        s = self.sim
        return {
            "scenario": s.scenario.name,
            "seed": s.scenario.seed,
            "world_frame": s.scenario.world_frame,
            "sim_time_s": round(s.time_s, 3),
            "steps": s.steps,
            "falls": s.falls,
            "relocations": s.relocations,
            "camera_hz": CONTROL_HZ / self._camera_every if self._camera_every else 0.0,
            "frames": self.frames,
            "frames_skipped_on_restart": self.frames_skipped,
            "commands": self.commands_received,
            "commands_rejected": self.commands_rejected,
            "override": "none" if self.override is None else ",".join(f"{v:.2f}" for v in self.override),
        }

    def close(self) -> None:
        self.sim.close()


def camera_model(cap: onboard_camera.Capture) -> CameraModel:
    """The published camera model of a capture: its intrinsics and its pose at capture time."""
    k = cap.intrinsics
    return CameraModel(
        width=k.width,
        height=k.height,
        fx=k.fx,
        fy=k.fy,
        cx=k.cx,
        cy=k.cy,
        T_world_camera=cap.T_world_camera.ravel().tolist(),
    )


def _pose(position: np.ndarray, orientation_xyzw: np.ndarray) -> Pose:
    q = np.asarray(orientation_xyzw, dtype=float)
    return Pose(position=position.tolist(), orientation_xyzw=(q / np.linalg.norm(q)).tolist())
