"""The A1 quadruped in a PyBullet world: loading, state, joint targets, contacts, reset."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb
import pybullet_data

from services.simulator import leg_kinematics as kin
from services.simulator.trot_controller import NOMINAL_FOOT_HIP, GaitParams

MOTOR_JOINTS = (1, 3, 4, 6, 8, 9, 11, 13, 14, 16, 18, 19)
TOE_LINKS = (5, 10, 15, 20)
TOE_RADIUS = 0.02
POSITION_GAIN = 0.2
VELOCITY_GAIN = 1.0
MAX_TORQUE = 33.5
LINK_FRICTION = 1.0  # PyBullet multiplies the two bodies' mu, so the terrain's mu is the contact's
ROBOT_GROUP, TERRAIN_GROUP = 0b100, 0b001


@dataclass(frozen=True)
class RobotState:
    position: np.ndarray  # (3,) base CoM, world
    orientation_xyzw: np.ndarray  # (4,)
    rotation: np.ndarray  # (3, 3) base to world
    linear_velocity_world: np.ndarray
    angular_velocity_world: np.ndarray
    joint_position: np.ndarray  # (12,)
    joint_velocity: np.ndarray  # (12,)
    foot_sole_world: np.ndarray  # (4, 3) lowest point of each toe sphere

    @property
    def linear_velocity_base(self) -> np.ndarray:
        return self.rotation.T @ self.linear_velocity_world

    @property
    def angular_velocity_base(self) -> np.ndarray:
        return self.rotation.T @ self.angular_velocity_world

    @property
    def projected_gravity(self) -> np.ndarray:
        return self.rotation.T @ np.array([0.0, 0.0, -1.0])


class A1Robot:
    def __init__(self, client: int):
        self.client = client
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
        self.body = pb.loadURDF("a1/a1.urdf", [0, 0, 0.4], physicsClientId=client)
        n = pb.getNumJoints(self.body, physicsClientId=client)
        self.links = tuple(range(-1, n))
        for link in self.links:
            pb.changeDynamics(self.body, link, lateralFriction=LINK_FRICTION, physicsClientId=client)
            # Own collision group, so height rays (terrain mask only) never hit the robot.
            pb.setCollisionFilterGroupMask(self.body, link, ROBOT_GROUP, TERRAIN_GROUP, physicsClientId=client)
        self._colors = {v[1]: v[7] for v in pb.getVisualShapeData(self.body, physicsClientId=client)}
        self.visible = True
        self.standing_joints = kin.inverse(NOMINAL_FOOT_HIP + np.array([0.0, 0.0, -GaitParams().body_height])).reshape(
            12
        )

    def set_visible(self, visible: bool) -> None:
        """Show or hide the robot in rendered images (zero alpha is skipped by the renderer)."""
        if visible == self.visible:
            return
        self.visible = visible
        for link, rgba in self._colors.items():
            colour = rgba if visible else (*rgba[:3], 0.0)
            pb.changeVisualShape(self.body, link, rgbaColor=colour, physicsClientId=self.client)

    def reset(self, xy: tuple[float, float], yaw: float) -> None:
        c = self.client
        height = GaitParams().body_height + TOE_RADIUS + 0.005
        pb.resetBasePositionAndOrientation(
            self.body, [xy[0], xy[1], height], pb.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=c
        )
        pb.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        for j, q in zip(MOTOR_JOINTS, self.standing_joints, strict=True):
            pb.resetJointState(self.body, j, q, 0.0, physicsClientId=c)
        self.apply(self.standing_joints, np.zeros(12))

    def apply(self, targets: np.ndarray, target_velocities: np.ndarray) -> None:
        pb.setJointMotorControlArray(
            self.body,
            MOTOR_JOINTS,
            pb.POSITION_CONTROL,
            targetPositions=targets.tolist(),
            targetVelocities=target_velocities.tolist(),
            positionGains=[POSITION_GAIN] * 12,
            velocityGains=[VELOCITY_GAIN] * 12,
            forces=[MAX_TORQUE] * 12,
            physicsClientId=self.client,
        )

    def state(self) -> RobotState:
        c = self.client
        pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=c)
        lin, ang = pb.getBaseVelocity(self.body, physicsClientId=c)
        joints = pb.getJointStates(self.body, MOTOR_JOINTS, physicsClientId=c)
        toes = pb.getLinkStates(self.body, TOE_LINKS, physicsClientId=c)
        soles = np.array([t[4] for t in toes]) - np.array([0.0, 0.0, TOE_RADIUS])
        return RobotState(
            position=np.array(pos),
            orientation_xyzw=np.array(orn),
            rotation=np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3),
            linear_velocity_world=np.array(lin),
            angular_velocity_world=np.array(ang),
            joint_position=np.array([j[0] for j in joints]),
            joint_velocity=np.array([j[1] for j in joints]),
            foot_sole_world=soles,
        )

    def foot_contacts(self) -> list[list[tuple]]:
        """PyBullet contact points of each toe with anything else."""
        return [
            pb.getContactPoints(bodyA=self.body, linkIndexA=link, physicsClientId=self.client) for link in TOE_LINKS
        ]
