"""The full stack over real Zenoh, ~60 s of simulated time: the closed loop learns."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation import run_folder
from evaluation.confidence_ablation import run_confidence_ablation
from evaluation.mission_demo import confidence_ablation, run_mission
from evaluation.mission_report import write_report
from evaluation.mission_scorer import finite_mean

pytestmark = pytest.mark.e2e


def test_closed_loop_labels_graph_weights_and_iou(tmp_path):
    scorer, facts = run_mission(tmp_path, duration_s=60.0, progress_every_s=15.0)
    assert facts["sim_seconds"] >= 55.0
    assert scorer.footholds > 50, "foothold labels flowed"
    assert scorer.graph is not None and scorer.graph.node_count >= 3, "the graph grew"
    assert scorer.graph.supervised_node_count >= 1
    assert max(scorer.weights_step) >= 1, "weights were published"
    trained = scorer.trained_frames()
    assert trained, "inference hot-swapped to trained weights"
    untrained = [f.iou_gmm for f in scorer.frames if f.model_version == 0]
    late = [f.iou_gmm for f in trained[len(trained) // 2 :]]
    assert finite_mean(late) > 0.5, f"IoU rose above the floor: {finite_mean(late):.2f}"
    assert untrained, "frames before the first weights are scored too"
    assert finite_mean(late) > finite_mean(untrained)
    assert all(n == 0 for n in facts["restarts"].values()), facts["restarts"]
    assert facts["cannot_start"] == []
    # Figure abl1 on the graph the stack left, and the report around it.
    ablation = confidence_ablation(tmp_path, scorer)
    assert ablation is not None and ablation.images >= 3
    at_20 = ablation.at_step(20)
    assert at_20 is not None and at_20 > 0.7, ablation
    report = write_report(tmp_path, scorer, facts, None, ablation)
    assert report["targets"]["iou_gmm_at_step_20"]["measured"] == at_20
    # How often WVN's threshold made the GMM mask (unimodal errors), online and in abl1.
    assert "fell back to WVN's threshold on" in report["targets"]["iou_gmm"]["note"]
    assert len(ablation.gmm_fallback_share) == len(ablation.steps)
    assert all(0.0 <= share <= 1.0 for share in ablation.gmm_fallback_share)
    # The run folder repeats it: `python -m evaluation.confidence_ablation <run>` gives the same curve.
    maps, visited = run_folder.load_material_maps(tmp_path)
    again = run_confidence_ablation(run_folder.graph_store(tmp_path), maps, visited)
    assert (again.steps, again.frames, again.materials) == (ablation.steps, ablation.frames, ablation.materials)
    np.testing.assert_allclose(again.iou_gmm, ablation.iou_gmm, atol=1e-6)
    for name in ("report.md", "report.json", "confidence_ablation.png", "material_maps.npz", "iou_vs_step.png"):
        assert (tmp_path / name).stat().st_size > 0, name
