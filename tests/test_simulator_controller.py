"""The A1 kinematics and trot controller on flat ground."""

import numpy as np
import pybullet as pb
import pytest

from services.simulator import leg_kinematics as kin
from services.simulator.a1_robot import MOTOR_JOINTS, TOE_LINKS, A1Robot
from services.simulator.command_schedules import CommandRanges
from services.simulator.materials import MATERIALS
from services.simulator.scenarios import SCENARIOS, Scenario, build_scenario
from services.simulator.simulation import Simulation
from services.simulator.terrain import TerrainLayout, make_patch


def test_inverse_kinematics_inverts_forward_kinematics():
    rng = np.random.default_rng(0)
    q = np.stack([rng.uniform(-0.5, 0.5, 4), rng.uniform(0.2, 1.2, 4), rng.uniform(-2.4, -1.0, 4)], axis=1)
    np.testing.assert_allclose(kin.inverse(kin.forward(q)), q, atol=1e-9)


def test_forward_kinematics_matches_the_urdf():
    client = pb.connect(pb.DIRECT)
    try:
        robot = A1Robot(client)
        q = np.array([[0.1, 0.9, -1.8], [-0.2, 0.5, -1.2], [0.3, 1.1, -2.0], [0.0, 0.7, -1.5]])
        for j, angle in zip(MOTOR_JOINTS, q.ravel(), strict=True):
            pb.resetJointState(robot.body, j, angle, physicsClientId=client)
        base, orn = pb.getBasePositionAndOrientation(robot.body, physicsClientId=client)
        rotation = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        toes = np.array([pb.getLinkState(robot.body, t, physicsClientId=client)[4] for t in TOE_LINKS])
        measured = (toes - np.array(base)) @ rotation
        np.testing.assert_allclose(measured, kin.forward(q) + kin.HIP_FROM_COM, atol=1e-5)
    finally:
        pb.disconnect(client)


def _flat_ground(command: tuple[float, float, float]) -> Scenario:
    rng = np.random.default_rng(0)
    concrete = next(m for m in MATERIALS if m.name == "concrete")
    layout = TerrainLayout([make_patch(rng, (-40.0, -40.0, 40.0, 40.0), concrete)])
    return Scenario("flat", 0, layout, (0.0, 0.0), 0.0, lambda t, p, yaw: np.array(command))


@pytest.mark.parametrize("vx", [0.8, -0.8])
def test_trot_stays_upright_30_s_and_tracks_forward_command_within_10_percent(vx):
    sim = Simulation(_flat_ground((vx, 0.0, 0.0)))
    velocities = []
    for _ in range(1500):  # 30 s
        r = sim.step()
        if r.stamp_ns > 5e9:  # after the command ramp
            velocities.append(r.state.linear_velocity_base)
        assert r.state.rotation[2, 2] > 0.9, "trunk tilted more than 25 degrees"
    sim.close()
    assert sim.falls == 0
    mean = np.mean(velocities, axis=0)
    assert abs(mean[0] - vx) <= 0.1 * abs(vx), f"mean forward velocity {mean[0]:.3f} for command {vx}"
    assert abs(mean[1]) < 0.1


def test_commands_are_rate_limited():
    sim = Simulation(_flat_ground((1.0, 0.0, 0.3)))
    commands = np.array([sim.step().command for _ in range(10)])
    sim.close()
    step = np.abs(np.diff(commands, axis=0, prepend=0)).max(axis=0)
    assert step[0] <= 1.0 * 0.02 + 1e-9 and step[2] <= 1.0 * 0.02 + 1e-9


def test_a_fall_is_detected_counted_and_the_robot_reset_in_a_new_segment():
    sim = Simulation(_flat_ground((0.5, 0.0, 0.0)))
    for _ in range(50):
        assert not sim.step().segment_start or sim.steps == 1
    pb.resetBasePositionAndOrientation(
        sim.robot.body, [3.0, 0.0, 0.3], pb.getQuaternionFromEuler([3.0, 0, 0]), physicsClientId=sim.client
    )
    sim.step()
    assert sim.falls == 1
    r = sim.step()
    assert r.segment_start and r.state.rotation[2, 2] > 0.95
    np.testing.assert_allclose(r.state.position[:2], [0.0, 0.0], atol=0.05)
    sim.close()


def test_no_joint_velocity_kick_at_the_start_or_after_a_restart(monkeypatch):
    sim = Simulation(_flat_ground((0.5, 0.0, 0.0)))
    sent: list[np.ndarray] = []
    apply = sim.robot.apply
    monkeypatch.setattr(sim.robot, "apply", lambda q, dq: (sent.append(np.asarray(dq)), apply(q, dq)))
    sim.step()  # the first step from the standing pose
    first = np.abs(sent[0]).max()
    pb.resetBasePositionAndOrientation(
        sim.robot.body, [3.0, 0.0, 0.3], pb.getQuaternionFromEuler([3.0, 0, 0]), physicsClientId=sim.client
    )
    sim.step()  # falls: the robot restarts
    sent.clear()
    sim.step()
    after_restart = np.abs(sent[0]).max()
    walking = max(np.abs(v).max() for v in sent[1:])
    assert first < 1.0 and after_restart < 1.0, (first, after_restart)  # was ~22 rad/s on every hip
    assert walking > 0  # the trot's own target velocities still go through
    sim.close()


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_scenarios_commands_keep_within_the_decoders_training_ranges(name):
    """Commands beyond them would give the decoder windows unlike any it was trained on."""
    scenario = build_scenario(name, seed=3)
    ranges = CommandRanges()
    rng = np.random.default_rng(0)
    for t in np.arange(0.0, 120.0, 0.1):  # anywhere, facing anywhere: off the path, the turns are sharpest
        position = np.array([*rng.uniform(-8, 8, 2), 0.3])
        vx, vy, yaw_rate = scenario.commands(float(t), position, float(rng.uniform(-np.pi, np.pi)))
        assert ranges.vx[0] <= vx <= ranges.vx[1] and ranges.vy[0] <= vy <= ranges.vy[1]
        assert ranges.yaw_rate[0] <= yaw_rate <= ranges.yaw_rate[1]
