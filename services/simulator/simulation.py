"""One simulated robot in one scenario: physics, controller, sensing, falls and resets.

Used by the live core (one control step per tick) and by the dataset recorder (as fast as
the CPU allows). Physics runs at 250 Hz, 5 substeps per 20 ms control step; the controller's
joint targets are recomputed at every substep.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb

from proto.messages import CONTROL_DT, CONTROL_PERIOD_NS
from services.simulator import onboard_camera
from services.simulator.a1_robot import A1Robot, RobotState
from services.simulator.height_sampler import HeightSampler
from services.simulator.scenarios import Scenario, build_scenario
from services.simulator.terrain import BuiltTerrain
from services.simulator.trot_controller import TrotController

SUBSTEPS = 5
PHYSICS_DT = CONTROL_DT / SUBSTEPS
FALL_HEIGHT = 0.14  # base CoM below this above the ground: fallen
FALL_UPRIGHT = 0.5  # base z axis' vertical component below this (tilt > 60 deg): fallen


@dataclass(frozen=True)
class StepResult:
    stamp_ns: int
    command: np.ndarray  # (3,) rate-limited command being tracked
    state: RobotState
    joint_target: np.ndarray  # (12,)
    leg_phase: np.ndarray  # (4,)
    foot_contact: np.ndarray  # (4,) bool
    heights: np.ndarray  # (4, N)
    gt_friction: np.ndarray  # (4,)
    gt_stiffness: np.ndarray
    gt_material: np.ndarray  # (4,) int32
    segment_start: bool  # first step of a continuous segment (start, after a fall or a move back)

    def proprioception_fields(self) -> dict[str, np.ndarray]:
        """The fields of proto.messages.Proprioception, named as there (live messages and dataset rows)."""
        st = self.state
        return {
            "command": self.command,
            "base_linear_velocity": st.linear_velocity_base,
            "base_angular_velocity": st.angular_velocity_base,
            "projected_gravity": st.projected_gravity,
            "joint_position": st.joint_position,
            "joint_velocity": st.joint_velocity,
            "joint_target": self.joint_target,
            "leg_phase": self.leg_phase,
            "foot_contact": self.foot_contact,
            "foot_position_world": st.foot_sole_world,
            "segment_start": self.segment_start,
        }


class Simulation:
    def __init__(self, scenario: str | Scenario, seed: int = 0, visual: bool = False):
        self.scenario = scenario if isinstance(scenario, Scenario) else build_scenario(scenario, seed)
        self.client = pb.connect(pb.DIRECT)
        c = self.client
        try:
            pb.setGravity(0, 0, -9.81, physicsClientId=c)
            pb.setPhysicsEngineParameter(fixedTimeStep=PHYSICS_DT, numSubSteps=1, physicsClientId=c)
            self.terrain = BuiltTerrain(c, self.scenario.layout, visual)
            self.robot = A1Robot(c)
            self.controller = TrotController()
            self.heights = HeightSampler(c)
            self.rng = np.random.default_rng(self.scenario.seed + 7919)
            self.steps = 0
            self.falls = 0
            self.relocations = 0
            self._restart(self.scenario.start_xy, self.scenario.start_yaw)
        except BaseException:  # a long-lived process (a dataset worker, the demo) must not keep the client
            pb.disconnect(physicsClientId=c)
            raise

    @property
    def time_s(self) -> float:
        return self.steps * CONTROL_DT

    @property
    def stamp_ns(self) -> int:
        return self.steps * CONTROL_PERIOD_NS

    @property
    def restarted(self) -> bool:
        """The last step ended in a fall or a relocation: the state is the restart pose, not the
        one that step's messages describe."""
        return self._new_segment

    def _restart(self, xy: tuple[float, float], yaw: float) -> None:
        self.robot.reset(xy, yaw)
        self.controller.reset()
        # The controller's first target, not the standing pose: its nominal feet sit 2.5 cm aft, and
        # a target velocity from the standing pose would kick every hip at ~20 rad/s on each restart.
        self._previous_target: np.ndarray | None = None
        self._new_segment = True
        self.state = self.robot.state()

    def _restart_somewhere(self) -> None:
        s = self.scenario
        if s.random_restart:
            x0, y0, x1, y1 = s.layout.bounds
            m = s.margin + 2.0
            xy = (float(self.rng.uniform(x0 + m, x1 - m)), float(self.rng.uniform(y0 + m, y1 - m)))
            self._restart(xy, float(self.rng.uniform(-np.pi, np.pi)))
        else:
            self._restart(s.start_xy, s.start_yaw)

    def desired_command(self) -> np.ndarray:
        yaw = float(pb.getEulerFromQuaternion(self.state.orientation_xyzw.tolist())[2])
        return self.scenario.commands(self.time_s, self.state.position, yaw)

    def step(self, override: np.ndarray | None = None) -> StepResult:
        """Advance one control step towards `override` (vx, vy, yaw rate) or the scenario's command."""
        desired = self.desired_command() if override is None else np.asarray(override, dtype=float)
        command = self.controller.track(desired, CONTROL_DT).copy()
        st = self.state
        measured = np.array([*st.linear_velocity_base[:2], st.angular_velocity_base[2]])
        for _ in range(SUBSTEPS):
            target = self.controller.advance(PHYSICS_DT, measured)
            previous = target if self._previous_target is None else self._previous_target
            self.robot.apply(target, (target - previous) / PHYSICS_DT)
            self._previous_target = target
            pb.stepSimulation(physicsClientId=self.client)
        self.steps += 1
        self.state = st = self.robot.state()
        contacts = self.robot.foot_contacts()
        patch = self.terrain.patch_at(st.foot_sole_world[:, :2])
        result = StepResult(
            stamp_ns=self.stamp_ns,
            command=command,
            state=st,
            joint_target=target.copy(),
            leg_phase=self.controller.phase(),
            foot_contact=np.array([len(c) > 0 for c in contacts]),
            heights=self.heights.sample(st.foot_sole_world),
            gt_friction=self.terrain.friction[patch],
            gt_stiffness=self.terrain.stiffness[patch],
            gt_material=self.terrain.material[patch],
            segment_start=self._new_segment,
        )
        self._new_segment = False
        self._check_fall_and_bounds()
        return result

    def _check_fall_and_bounds(self) -> None:
        st = self.state
        if st.position[2] < FALL_HEIGHT or st.rotation[2, 2] < FALL_UPRIGHT:
            self.falls += 1
            self._restart_somewhere()
            return
        x0, y0, x1, y1 = self.scenario.layout.bounds
        m = self.scenario.margin
        x, y = st.position[:2]
        if not (x0 + m < x < x1 - m and y0 + m < y < y1 - m):
            self.relocations += 1
            self._restart_somewhere()

    def capture(self, width: int, height: int) -> onboard_camera.Capture:
        """Onboard camera image at the current state. The camera does not see the robot's own body;
        a render from outside shows it after ``self.robot.set_visible(True)``."""
        self.robot.set_visible(False)
        T = onboard_camera.camera_pose(self.state.position, self.state.rotation)
        return onboard_camera.capture(self.client, onboard_camera.Intrinsics.from_fov(width, height), T)

    def close(self) -> None:
        self.terrain.close()
        pb.disconnect(physicsClientId=self.client)
