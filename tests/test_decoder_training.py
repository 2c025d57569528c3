"""Decoder data path and training on a tiny synthetic dataset in the recorder's format."""

import json

import h5py
import numpy as np
import pytest
import torch

from proto.messages import CONTROL_DT
from services.decoder import data_curve, evaluate, train
from services.decoder.dataset import FRICTION_EDGES, IntervalWeights, WindowSet, load_split
from services.decoder.episode_replay import episode_messages
from services.decoder.observation import live_fields, observation, proprio_dim
from services.decoder.physical_decoder import Checkpoint, RunningNorm
from services.decoder.synthetic_dataset import SAMPLES_PER_FOOT, write_dataset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("decoder_data"), steps=400)


def test_live_messages_and_dataset_rows_give_one_observation(dataset):
    path = next((dataset / "train").glob("*.h5"))
    with h5py.File(path) as f:
        batch_p, batch_g = observation({n: f[n][()] for n in f})
    for t, pair in enumerate(episode_messages(path)):
        live_p, live_g = observation(live_fields(*pair))
        np.testing.assert_allclose(live_p, batch_p[t], rtol=1e-6)
        np.testing.assert_allclose(live_g, batch_g[t], rtol=1e-6)
    assert batch_p.shape == (400, proprio_dim()) and batch_g.shape == (400, 4 * SAMPLES_PER_FOOT)


def test_windows_never_cross_a_segment_start(dataset):
    ws = WindowSet(load_split(dataset, "train"), 50, "friction")
    seg = ws.episodes[0].steps // 3  # synthetic episodes restart a segment there
    p, _, valid, _ = ws.batch(np.array([seg, seg + 10, seg + 60, 5]))
    assert valid[0].sum() == 1 and valid[1].sum() == 11 and valid[2].all() and valid[3].sum() == 6
    np.testing.assert_array_equal(p[1, -1], ws.proprio[seg + 10])
    np.testing.assert_array_equal(p[1, -11], ws.proprio[seg])


def test_a_data_budget_loads_whole_episodes_up_to_it_in_seed_order(tmp_path):
    root = write_dataset(tmp_path, steps=60, seeds={"train": [10, 2, 1]})
    episode_hours = 60 * CONTROL_DT / 3600
    # Two episodes' hours as one would type them, rounded up or down: two episodes, in seed order.
    for budget in (round(2 * episode_hours, 9), round(2 * episode_hours, 5), 2 * episode_hours - 1e-6):
        assert [e.path.name for e in load_split(root, "train", budget)] == ["random_1.h5", "random_2.h5"]
    # An episode loads while at least half of it fits.
    assert len(load_split(root, "train", 1.6 * episode_hours)) == 2
    assert len(load_split(root, "train", 1.4 * episode_hours)) == 1
    assert len(load_split(root, "train")) == 3


def test_interval_weights_balance_rare_ranges():
    labels = np.concatenate([np.full(900, 0.85), np.full(100, 0.05)])
    w = IntervalWeights(FRICTION_EDGES, labels)
    assert w(np.array([0.05]))[0] == pytest.approx(9 * w(np.array([0.85]))[0])
    assert w(labels).mean() == pytest.approx(1.0)


def test_the_loss_weights_each_label_group_by_its_own_intervals_capped():
    # Baseline labels: friction in columns 0-3, stiffness in 4-7. Friction: 1 in 1000 windows in
    # 0.0-0.1 (weight capped at 10x the common interval's); stiffness: half and half.
    friction = np.full((1000, 4), 0.85, np.float32)
    friction[0] = 0.05
    stiffness = np.where(np.arange(1000)[:, None] % 2 == 0, 2.5, 7.5).astype(np.float32) * np.ones((1, 4))
    labels = np.concatenate([friction, stiffness], axis=1)
    weights = train.WeightedLoss("baseline", labels, beta=0.1).weights(torch.from_numpy(labels[:2])).numpy()
    rare, common = weights[0, 0], weights[1, 0]
    assert rare == pytest.approx(10 * common)
    assert 0.999 * common + 0.001 * rare == pytest.approx(1.0)
    np.testing.assert_allclose(weights[:, 4:], 1.0)


def test_published_valid_windows_are_the_ones_scored(dataset):
    windows = WindowSet(load_split(dataset, "test"), 50, "baseline")
    ends = windows.ends()
    truth = evaluate.window_truth(windows, ends)
    valid = windows.published_valid(ends, 50)
    # Predictions right where the decoder publishes, off by 1 where it does not yet.
    pred = {name: np.where(valid[:, None], t, t + 1.0) for name, t in truth.items()}
    full = evaluate.full_history_mae(windows, ends, pred, truth)
    assert 0.5 < full["share"] < 1.0 and full["friction"]["ours"] == 0.0 and full["stiffness"]["ours"] == 0.0
    assert evaluate.scenario_mae("friction", truth["friction"], pred, valid) == {"ours": 0.0, "baseline": None}


def _train(dataset, tmp_path, model, epochs, extra=()):
    args = train.parse_args(
        [
            "--model",
            model,
            "--data",
            str(dataset),
            "--out",
            str(tmp_path / model),
            "--export",
            str(tmp_path / "models" / f"{model}.pt"),
            "--epochs",
            str(epochs),
            "--stride",
            "1",
            "--val-stride",
            "4",
            "--hidden",
            "24",
            "--patience",
            "50",
            *extra,
        ]
    )
    return train.train(args)


def test_training_lowers_the_loss_and_resumes(dataset, tmp_path):
    result = _train(dataset, tmp_path, "friction", 4)
    losses = [h["train_loss"] for h in result["state"]["history"]]
    assert losses[-1] < 0.8 * losses[0]
    assert (tmp_path / "friction" / "last.pt").exists() and (tmp_path / "friction" / "curve.png").exists()
    card = (tmp_path / "models" / "friction.md").read_text()
    assert "python -m services.decoder.train" in card and "train_seeds" in card
    resumed = _train(dataset, tmp_path, "friction", 5, ("--lr", "3e-4"))
    assert [h["epoch"] for h in resumed["state"]["history"]] == [1, 2, 3, 4, 5]
    # The resumed run went on at its own learning rate, and its run record says so.
    saved = torch.load(tmp_path / "friction" / "last.pt", weights_only=False)
    assert [g["lr"] for g in saved["optimizer"]["param_groups"]] == [3e-4]
    assert [r["lr"] for r in resumed["state"]["runs"]] == [1e-3, 3e-4]
    assert resumed["state"]["history"][:4] == result["state"]["history"]
    # The card lists both runs, so the shipped checkpoint says how it was reached.
    assert [r["from_epoch"] for r in resumed["state"]["runs"]] == [0, 4]
    assert "each resuming the one before" in (tmp_path / "models" / "friction.md").read_text()
    # The exported checkpoint says where its height samples lay, for the live decoder to check.
    episode = next(iter(sorted((dataset / "train").glob("*.h5"))))
    with h5py.File(episode) as f:
        trained_on = f["pattern_xy"][()]
    exported = Checkpoint.load(tmp_path / "models" / "friction.pt")
    np.testing.assert_array_equal(exported.height_pattern, trained_on)


def test_statistics_ingest_the_episodes_a_grown_dataset_adds_once(dataset, tmp_path):
    one_episode = load_split(dataset, "train")[0].steps * CONTROL_DT / 3600
    first = _train(dataset, tmp_path, "baseline", 1, ("--max-train-hours", f"{one_episode}", "--no-export"))
    assert first["statistics_hours"] == pytest.approx(one_episode)
    grown = _train(dataset, tmp_path, "baseline", 3, ("--no-export",))
    episodes = load_split(dataset, "train")
    all_hours = sum(e.steps for e in episodes) * CONTROL_DT / 3600
    # The exported network's statistics: those of its epoch, the first run's or one that ingested all.
    best_is_first = grown["state"]["best_epoch"] == 1
    assert grown["statistics_hours"] == pytest.approx(one_episode if best_is_first else all_hours)
    saved = torch.load(tmp_path / "baseline" / "last.pt", weights_only=False)
    # Every window visited once, in the first epoch of the run that first saw its episode (stride 1;
    # each epoch leaves out its last partial batch).
    windows = WindowSet(episodes, 50, "baseline")
    count = float(saved["model"]["label_norm.count"])
    assert len(windows) - 2 * 64 < count <= len(windows)
    np.testing.assert_allclose(saved["model"]["label_norm.mean"].numpy(), windows.labels.mean(0), rtol=0.05)
    assert sorted(saved["state"]["ingested"]) == sorted(e.name for e in episodes)
    # Resumed on less data, the statistics still hold what they ingested before.
    _train(dataset, tmp_path, "baseline", 4, ("--max-train-hours", f"{one_episode}", "--no-export"))
    saved = torch.load(tmp_path / "baseline" / "last.pt", weights_only=False)
    assert sum(saved["state"]["ingested"].values()) == pytest.approx(all_hours)


def test_a_resumed_run_has_its_own_patience_and_scores_its_best_under_its_own_loss(dataset, tmp_path):
    never_better = ("--min-delta", "1.0", "--patience", "2", "--no-export")  # every epoch counts as flat
    one_episode = load_split(dataset, "train")[0].steps * CONTROL_DT / 3600
    first = _train(dataset, tmp_path, "friction", 10, (*never_better, "--max-train-hours", f"{one_episode}"))
    assert len(first["state"]["history"]) == 2
    # The whole training set, at a learning rate that spoils the network: the best stays the first run's.
    resumed = _train(dataset, tmp_path, "friction", 10, (*never_better, "--lr", "3.0"))
    assert len(resumed["state"]["history"]) == 4  # two more epochs, not one
    # Its best so far was scored anew, under the loss weights and label statistics of the grown training set.
    train_set = WindowSet(load_split(dataset, "train"), 50, "friction")
    val_set = WindowSet(load_split(dataset, "val"), 50, "friction")
    model = Checkpoint("friction", "twin", first["config"], first["state"]["best_state"]).build()
    loss = train.WeightedLoss("friction", train_set.labels, 0.1)
    saved = torch.load(tmp_path / "friction" / "last.pt", weights_only=False)["model"]
    scale = RunningNorm(4)  # the label statistics once the grown set was ingested, as epochs 3 and 4 were scored
    scale.load_state_dict({k.removeprefix("label_norm."): v for k, v in saved.items() if k.startswith("label_norm.")})
    assert not torch.equal(scale.mean, model.label_norm.mean)
    rescored = train.validate(model, loss, val_set, val_set.ends(4), "friction", scale)
    assert rescored["val_loss"] != pytest.approx(first["state"]["best_val"])  # weights and scale did change
    assert resumed["state"]["best_epoch"] == first["state"]["best_epoch"]
    # What a card would say of the exported network is its own: one episode's statistics, the rescored loss.
    assert resumed["statistics_hours"] == pytest.approx(one_episode)
    assert resumed["state"]["best_history"]["val_loss"] == resumed["state"]["best_val"]
    assert resumed["state"]["best_val"] == pytest.approx(rescored["val_loss"], rel=1e-6)


def test_training_on_episodes_of_two_height_patterns_is_refused_before_it_starts(tmp_path):
    root = write_dataset(tmp_path / "data", steps=200)
    episode = sorted((root / "train").glob("*.h5"))[-1]
    with h5py.File(episode, "r+") as f:
        f["pattern_xy"][...] = 2 * f["pattern_xy"][()]
    with pytest.raises(ValueError, match=f"{episode.stem}: its height samples lie elsewhere"):
        _train(root, tmp_path, "friction", 1)


def test_evaluation_report_has_every_part(dataset, tmp_path):
    for model in ("friction", "stiffness", "baseline"):
        _train(dataset, tmp_path, model, 1)
    data_curve.main(
        [
            "--data",
            str(dataset),
            "--models",
            str(tmp_path / "models"),
            "--runs",
            str(tmp_path / "curve"),
            "--hours",
            "0.003",
            "--max-minutes",
            "0",
            "--test-stride",
            "3",
        ]
    )
    report = evaluate.evaluate(
        evaluate.parse_args(
            [
                "--data",
                str(dataset),
                "--models",
                str(tmp_path / "models"),
                "--out",
                str(tmp_path / "report"),
                "--stride",
                "3",
            ]
        )
    )
    for name in ("friction", "stiffness"):
        assert report["mae"][name]["ours"] is not None and report["mae"][name]["baseline"] is not None
        assert len(report["intervals"][name]) == (10 if name == "friction" else 9)
        assert 0 < report["gate_proprio_weight"][name]["proprio_path"] < 1
    full = report["mae_full_history"]
    assert 0 < full["share"] < 1 and full["friction"]["ours"] is not None  # the synthetic episodes restart
    assert set(report["scenarios"]) == {"whiteboard", "foam"}
    assert len(report["scenarios"]["whiteboard"]["transitions"]) == 4
    assert [p["source"].split(",")[0] for p in report["data_curve"]] == ["retrained", "shipped models"]
    assert report["data_curve"][0]["train_hours"] < report["data_curve"][1]["train_hours"]
    for point in report["data_curve"]:  # each point compares ours with the baseline
        assert {"mae_friction", "mae_baseline_friction", "mae_stiffness", "mae_baseline_stiffness"} <= point.keys()
    observability = report["friction_observability"]
    assert len(observability["slip_by_friction"]) == 10
    assert sum(r["stance_steps"] for r in observability["slip_by_friction"]) > 0
    assert abs(sum(r["share"] for r in observability["error_by_contact"]) - 1.0) < 1e-9
    terrain = observability["error_by_terrain"]
    assert [(r["terrain"], r["friction"]) for r in terrain] == [
        ("generic", "0.0-0.2"),
        ("generic", ">=0.2"),
        ("library", "0.0-0.2"),
        ("library", ">=0.2"),
    ]
    assert abs(sum(r["share"] for r in terrain) - 1.0) < 1e-9  # no scenery under the synthetic feet
    # Generic under every foot in each test episode's first third: the windows ending there.
    episodes = load_split(dataset, "test")
    first_third = np.concatenate([np.arange(e.steps) < e.steps // 3 for e in episodes])
    generic_share = first_third[np.arange(0, first_third.size, 3)].mean()  # --stride 3
    assert sum(r["share"] for r in terrain if r["terrain"] == "generic") == pytest.approx(generic_share)
    assert 0.2 < generic_share < 0.5
    spread = observability["error_by_foot_spread"]
    assert [r["true_spread"] for r in spread] == ["0", "0-0.2", "0.2-0.5", ">=0.5"]
    assert abs(sum(r["share"] for r in spread) - 1.0) < 1e-9
    shared = observability["shared_error"]  # its values: test_shared_error_is_the_correlation_of_signed_errors_...
    assert set(shared) == {"error_correlation", "mae_of_the_average"} and -1 <= shared["error_correlation"] <= 1
    for fig in ("histboth.png", "phy_sim.png", "data_curve.png", "friction_observability.png", "report.json"):
        assert (tmp_path / "report" / fig).stat().st_size > 0
    assert json.loads((tmp_path / "report" / "report.json").read_text())["checks"].keys() == report["checks"].keys()
    assert "Test split" in (tmp_path / "models" / "friction.md").read_text()


def test_report_figures_are_the_known_answers_of_hand_made_series():
    truth = {"friction": np.array([[0.2, 0.4]]), "stiffness": np.array([[5.0, 7.0]])}
    pred = {"friction": np.array([[0.3, 0.4]]), "baseline_stiffness": np.array([[6.0, 4.0]])}
    mae = evaluate.mae_by_model(pred, truth)
    assert mae["friction"] == {"ours": pytest.approx(0.05), "baseline": None}
    assert mae["stiffness"] == {"ours": None, "baseline": pytest.approx(2.0)}
    # Front feet's truth drops at step 10, hind feet's at 70; the estimate settles 5 steps after each.
    steps = 100
    truth_series = np.ones((steps, 4))
    truth_series[10:, :2] = 0.0
    truth_series[70:, 2:] = 0.0
    estimate = np.ones((steps, 4))
    estimate[15:, :2] = 0.2
    estimate[75:, 2:] = 0.2
    estimate[12, :2] = 0.2  # one step below the level does not settle it
    rows = evaluate.transition_delays(truth_series, estimate, settle=10)
    assert [(r["truth_step"], r["pred_step"], r["delay"]) for r in rows] == [(10, 15, 5)] * 2 + [(70, 75, 5)] * 2
    assert evaluate.lag_between_pairs(rows) == {"truth_steps": 60.0, "estimate_steps": 60.0}
    by_interval = evaluate.interval_mae(np.array([0.05, 0.15, 0.12]), np.array([0.1, 0.15, 0.1]), None, FRICTION_EDGES)
    assert [(r["count"], r["mae_ours"]) for r in by_interval[:2]] == [
        (1, pytest.approx(0.05)),
        (2, pytest.approx(0.01)),
    ]


def test_stance_steps_count_contact_on_the_labelled_terrain_only():
    from services.decoder.dataset import Episode
    from services.decoder.friction_observability import stance_steps_on_label
    from services.decoder.observation import CONTACT_COLUMNS

    steps = 30
    proprio = np.zeros((steps, proprio_dim()), np.float32)
    contact = np.ones((steps, 4), np.float32)
    contact[10:13, 0] = 0.0  # foot 0 swings over a patch border at step 10
    proprio[:, CONTACT_COLUMNS] = contact
    friction = np.full((steps, 4), 0.2, np.float32)
    friction[10:, 0] = 0.8
    first = np.where(np.arange(steps) >= 25, 25, 0)  # a reset at step 25
    episode = Episode("e", "test", 0, 0.02, proprio, np.zeros((steps, 1), np.float32), friction, friction, first)
    stood = stance_steps_on_label(WindowSet([episode], 50, "friction"), np.array([5, 11, 20, 27]))
    # Foot 0: 6 steps on 0.2; none yet on 0.8; steps 13-20 on 0.8; after the reset, 25-27.
    np.testing.assert_array_equal(stood[:, 0], [6, 0, 8, 3])
    np.testing.assert_array_equal(stood[:, 1], [6, 12, 21, 3])


def test_model_card_commands_reproduce_each_run_on_a_grown_dataset(tmp_path):
    from services.decoder.model_card import write_card

    runs = [
        {"command": "python -m services.decoder.train --model friction --fresh", "train_hours": 3.5, "from_epoch": 0},
        {"command": "python -m services.decoder.train --model friction", "train_hours": 11.0, "from_epoch": 15},
    ]
    card = {"model": "friction", "runs": runs, "data": {"train_hours": 11.0}, "training": {}, "validation": {}}
    text = write_card(tmp_path / "friction.pt", card).read_text()
    assert "--model friction --fresh --max-train-hours 3.5   # 3.5 h" in text
    assert "--model friction   # 11.0 h" in text


def test_error_by_terrain_splits_generic_from_library_and_compares_with_the_best_constant():
    from services.decoder.friction_observability import error_by_terrain
    from services.simulator.materials import BY_NAME

    generic, ice = BY_NAME["generic"].id, BY_NAME["ice"].id
    material = np.array([[generic, generic, generic, ice], [generic, ice, ice, -1]])
    truth = np.array([[0.1, 0.4, 0.8, 0.05], [0.6, 0.07, 0.3, 0.5]], np.float32)
    # Each cell's pixels get their own error, so a wrong selection shows in every MAE.
    error = np.array([[0.01, 0.02, 0.04, 0.08], [0.16, 0.32, 0.64, 1.0]], np.float32)
    rows = {(r["terrain"], r["friction"]): r for r in error_by_terrain(material, truth, truth + error, truth - error)}
    assert rows["generic", ">=0.2"]["share"] == 3 / 8  # 0.4, 0.8, 0.6
    assert rows["generic", ">=0.2"]["mae_best_constant"] == pytest.approx((0.2 + 0.2 + 0.0) / 3)  # median 0.6
    assert rows["generic", ">=0.2"]["mae_ours"] == pytest.approx((0.02 + 0.04 + 0.16) / 3)
    assert rows["generic", "0.0-0.2"]["mae_baseline"] == pytest.approx(0.01)
    assert rows["library", "0.0-0.2"]["mae_ours"] == pytest.approx((0.08 + 0.32) / 2)  # ice at 0.05, 0.07
    assert rows["library", ">=0.2"]["share"] == 1 / 8  # ice at 0.3; the scenery foot (-1) is neither
    assert rows["library", ">=0.2"]["mae_baseline"] == pytest.approx(0.64)
    assert error_by_terrain(material, truth, truth, None)[0]["mae_baseline"] is None


def test_error_by_foot_spread_bands_windows_by_how_far_apart_the_feet_frictions_are():
    from services.decoder.friction_observability import error_by_foot_spread

    truth = np.array(
        [[0.5, 0.5, 0.5, 0.5], [0.1, 0.2, 0.1, 0.1], [0.1, 0.9, 0.1, 0.9], [0.3, 0.3, 0.6, 0.6]], np.float32
    )
    ours = truth + np.array([0.01, 0.02, 0.04, 0.08], np.float32)[:, None]  # each window its own error
    same_for_all_feet = np.repeat(truth.mean(axis=1, keepdims=True), 4, axis=1)
    rows = {r["true_spread"]: r for r in error_by_foot_spread(truth, ours, same_for_all_feet)}
    assert [rows[k]["share"] for k in ("0", "0-0.2", "0.2-0.5", ">=0.5")] == [0.25, 0.25, 0.25, 0.25]
    assert rows[">=0.5"]["mae_ours"] == pytest.approx(0.04)
    assert rows["0.2-0.5"]["mae_ours"] == pytest.approx(0.08)
    assert rows[">=0.5"]["mean_true_spread"] == pytest.approx(0.8)
    assert rows[">=0.5"]["mean_spread_ours"] == pytest.approx(0.8)
    assert rows[">=0.5"]["mean_spread_baseline"] == 0.0  # one estimate for all feet tells none apart
    assert rows[">=0.5"]["mae_baseline"] == pytest.approx(0.4)
    assert rows["0"]["mae_baseline"] == pytest.approx(0.0)
    assert error_by_foot_spread(truth, ours, None)[0]["mean_spread_baseline"] is None


def test_shared_error_is_the_correlation_of_signed_errors_and_the_error_of_the_average():
    from services.decoder.friction_observability import shared_error

    truth = np.zeros((2, 4), np.float32)
    ours = np.array([[0.1, -0.1, 0.2, 0.0], [0.3, 0.0, -0.2, 0.1]], np.float32)
    assert shared_error(truth, ours, ours)["error_correlation"] == pytest.approx(1.0)
    opposite = shared_error(truth, ours, -ours)
    assert opposite["error_correlation"] == pytest.approx(-1.0)
    assert opposite["mae_of_the_average"] == pytest.approx(0.0)  # opposite errors cancel
    assert shared_error(truth, ours, None) is None


def test_models_of_two_history_lengths_are_not_scored_on_one_window_set():
    from services.decoder.physical_decoder import DecoderConfig

    def checkpoint(history):
        return Checkpoint("friction", "twin", DecoderConfig(proprio_dim=4, extero_dim=4, history=history), {})

    assert evaluate.one_history({"friction": checkpoint(50), "baseline": checkpoint(50)}) == 50
    with pytest.raises(ValueError, match="need one history length"):
        evaluate.one_history({"friction": checkpoint(50), "baseline": checkpoint(20)})


@pytest.mark.parametrize(
    "tool, args, splits",
    [
        (train.main, ["--model", "friction"], ["train", "val"]),
        (evaluate.main, [], ["test"]),
        (data_curve.main, [], ["train", "val", "test"]),
    ],
    ids=["train", "evaluate", "data_curve"],
)
def test_a_tool_without_a_dataset_says_where_it_looked_in_one_line(tool, args, splits, tmp_path, capsys):
    data, out = tmp_path / "data", tmp_path / "out"
    data.mkdir()
    where = ["--out", str(out)] if tool is not data_curve.main else ["--runs", str(out), "--models", str(out)]
    with pytest.raises(SystemExit) as exit_:
        tool([*args, "--data", str(data), *where])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.splitlines()) == 1, err
    assert f"error: no recorded episodes in {', '.join(str(data / s) for s in splits)}" in err
    assert "`make dataset`" in err
    assert not out.exists()  # refused before it wrote anything


@pytest.mark.parametrize(
    "tool, args, refused",
    [
        (
            train.main,
            ["--model", "friction", "--epochs", "0"],
            "argument --epochs: 0: must be a whole number, 1 or more",
        ),
        (train.main, ["--model", "friction", "--lr", "nan"], "argument --lr: nan: must be a number above 0"),
        (
            train.main,
            ["--model", "friction", "--seed", "-1"],
            "argument --seed: -1: must be a whole number from 0 to 4294967295",
        ),
        (evaluate.main, ["--stride", "0"], "argument --stride: 0: must be a whole number, 1 or more"),
        (data_curve.main, ["--hours", "1", "-0.5"], "argument --hours: -0.5: must be a number above 0"),
    ],
)
def test_the_decoder_tools_refuse_numbers_they_cannot_run_with(tool, args, refused, capsys):
    # Refused by the parser, before the dataset is looked for: a 0 epochs or a NaN rate would
    # otherwise train nothing, or NaN weights, for as long as the data takes to load.
    with pytest.raises(SystemExit) as exit_:
        tool(args)
    assert exit_.value.code == 2 and refused in capsys.readouterr().err
