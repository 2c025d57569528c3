"""The in-process lockstep mission: every core of the service table, stepped in simulation time."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.lockstep_mission import (
    CannotStart,
    LockstepMission,
    _parse_overrides,
    argument_parser,
    main,
    run_lockstep,
    tick_schedule,
)


def test_overrides_take_json_values_and_plain_strings():
    parsed = _parse_overrides(["trainer.updates_per_step=8", "trainer.hidden=[64,4,64]", "simulator.robot=r2"])
    assert parsed == {"trainer": {"updates_per_step": 8, "hidden": [64, 4, 64]}, "simulator": {"robot": "r2"}}
    with pytest.raises(ValueError, match="service.field=value"):
        _parse_overrides(["updates_per_step=8"])


@pytest.mark.parametrize("setting", ["seed", "scenario"])
def test_the_missions_own_settings_are_refused_however_they_come(setting, capsys):
    """run_lockstep sets these from its own arguments, which would overwrite them without a word:
    from --set, and from a caller's settings (the benchmark's, a test's)."""
    with pytest.raises(CannotStart, match=f"^simulator.{setting}: the mission's own argument, --{setting}, sets it$"):
        run_lockstep(1.0, {"simulator": {setting: 3}})
    with pytest.raises(SystemExit) as exit_:
        main(["--set", f"simulator.{setting}=3", "--duration", "1"])
    assert exit_.value.code == 2
    assert f"simulator.{setting}: the mission's own argument, --{setting}, sets it" in capsys.readouterr().err


def test_a_file_a_service_cannot_start_with_ends_the_mission_in_one_line(tmp_path, capsys):
    missing = tmp_path / "missing.pt"
    with pytest.raises(SystemExit) as exit_:
        main(["--duration", "1", "--set", f"decoder.friction_checkpoint={missing}"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.splitlines()) == 1, err
    assert "error: decoder: cannot start:" in err and str(missing) in err


@pytest.mark.parametrize(
    "override, says",
    [
        ("trainer.bogus=1", "bogus: Extra inputs are not permitted"),
        ("trainer.learning_rate=-1", "learning_rate: Input should be greater than 0"),
    ],
)
def test_a_setting_the_service_would_refuse_ends_the_mission_in_one_line(override, says, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--duration", "1", "--set", override])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.splitlines()) == 1, err
    assert f"error: trainer: cannot start: ValidationError: {says}" in err  # as the service says it


@pytest.mark.parametrize(
    "argument, says",
    [
        (["--duration", "-5"], "-5: must be a number above 0"),
        (["--duration", "nan"], "nan: must be a number above 0"),
        (["--duration", "inf"], "inf: must be a number above 0"),
        (["--abl1", "-1"], "-1: must be a whole number, 0 or more"),
    ],
)
def test_a_duration_or_ablation_no_mission_can_run_is_refused(argument, says, capsys):
    with pytest.raises(SystemExit) as exit_:
        argument_parser().parse_args(argument)
    assert exit_.value.code == 2 and says in capsys.readouterr().err


def test_tickers_keep_their_rate_on_the_simulators_20_ms_steps():
    def ticks(times_ns, period_ns=250_000_000):
        due, count = 0, 0
        for now in times_ns:
            tick, due = tick_schedule(now, due, period_ns)
            count += tick
        return count

    steps = [t * 20_000_000 for t in range(9000)]  # 180 s
    assert ticks(steps) == 720  # 4 Hz, as the runner keeps it (not one every 260 ms: 693)
    restarted = steps[:500] + steps[:500]  # the simulator starts over after 10 s
    assert ticks(restarted) == 2 * 40
    assert ticks(steps[:50], period_ns=5_000_000) == 50  # a period under a step: once per step


def test_an_unknown_service_is_refused_before_anything_is_built():
    with pytest.raises(ValueError, match="no such service: nope"):
        LockstepMission({"nope": {}})


def test_a_misspelled_setting_in_the_environment_is_refused_as_the_service_would(monkeypatch):
    monkeypatch.setenv("PTP_TRAINER_LERNING_RATE", "0.1")
    with pytest.raises(ValueError, match="PTP_TRAINER_LERNING_RATE names no setting.*PTP_TRAINER_LEARNING_RATE"):
        LockstepMission()


def test_a_mission_closes_the_loop_and_replays_identically():
    first, _ = run_lockstep(8.0)
    second, _ = run_lockstep(8.0)
    assert first.footholds > 50
    assert max(first.weights_step) > 5  # the trainer published weights and inference served them
    assert any(f.model_version > 0 for f in first.frames)
    # Time comes from message headers only: the same mission, frame by frame.
    np.testing.assert_equal([f.__dict__ for f in first.frames], [f.__dict__ for f in second.frames])  # NaN == NaN
    assert first.visited == second.visited


def test_abl1_on_the_graph_a_mission_left_scores_held_out_images():
    scorer, ablation = run_lockstep(20.0, ablation_steps=10)
    # A fresh network, scored at every published version on the nodes it did not train on.
    assert ablation.steps == [2, 4, 6, 8, 10]
    assert ablation.images >= 3 and ablation.training_images >= 3 and ablation.nodes_without_truth == 0
    assert ablation.materials, "the truth has in-distribution materials"
    assert ablation.iou_gmm[-1] > 0.7


def test_a_relaunched_simulator_is_a_restart_for_every_reader(tmp_path):
    # The lockstep mission hands inputs over as the runner does (InputDelivery), so a simulator
    # started over mid-mission reaches each core's restart hook, not only its step.
    settings = {
        "self_supervision": {"store_path": str(tmp_path / "graph.sqlite")},
        "trainer": {"checkpoint_path": str(tmp_path / "trainer.pt"), "tick_hz": 2.0},
    }
    mission = LockstepMission(settings)
    try:
        trainer = next(s for s in mission.services if s.spec.name == "trainer")
        assert trainer.period_ns == 500_000_000  # its tick_hz, as the runner honours it
        mission.run(4.0)
        readers = [s for s in mission.services if s is not mission.simulator]
        assert {s.deliver.restarts for s in readers} == {0}
        mission.relaunch("simulator")  # its stamps start at 0 again, 4 s behind every reader
        # The trainer's ticks, and so its queries, follow the new stream, so it sees the graph's
        # data time start over in the batches it gets back.
        mission.run(4.5)
        after = {s.spec.name: s.deliver.restarts for s in readers}
        mission.relaunch("trainer")  # ticks first now, then on its schedule: no catching up from 0
        assert next(s for s in mission.services if s.spec.name == "trainer").next_tick_ns == mission.time_ns > 0
    finally:
        mission.close()
    assert len(after) == 4 and min(after.values()) >= 1, after
