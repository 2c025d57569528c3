"""The paper's figure `abl1`: confidence-mask IoU against the learning step, on a fixed dataset.

The paper trains on a recorded outdoor dataset (82 images) and plots, as training proceeds, the
mask IoU of its GMM threshold and of WVN's Gaussian threshold. Here the dataset is the Mission
Graph a mission leaves behind: its nodes' dense features and supervision masks. A fresh visual
network is trained from step 0 by the trainer's own core, its batches served by the
self-supervision core from a copy of the store, and every weights message the trainer publishes
is scored as inference would serve it: each node's image, its GMM and WVN masks (inference's own
thresholds) against the truth, the pixels of materials the robot stood on during the mission.

Online, the mission's IoU by learning step mixes two things: how fast the thresholds converge,
and how fast the robot reaches new materials (which the camera sees seconds before a foot
labels them). Offline every material of the dataset is labelled from step 0, so this curve
measures the first alone, as the paper's figure does.

    python -m evaluation.confidence_ablation runs/<run>   (a `make demo` run folder)
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from evaluation.mission_scorer import iou
from proto import topics as t
from proto.messages import ModelWeights
from services.inference.confidence import GmmThreshold, confidence_masks
from services.inference.visual_network import load_weights, pixel_reconstruction_error
from shared.service_core import Envelope
from shared.service_main import load_service


@dataclass(frozen=True)
class AblationCurve:
    steps: list[int]  # learning step of each scored weights message
    iou_gmm: list[float]  # mean over the dataset's images
    iou_baseline: list[float]
    images: int  # nodes scored (those with a ground-truth material map)
    nodes_without_truth: int

    def at_step(self, step: int, which: str = "gmm") -> float | None:
        """IoU of the last weights published at or before `step`."""
        values = self.iou_gmm if which == "gmm" else self.iou_baseline
        before = [v for s, v in zip(self.steps, values, strict=True) if s <= step]
        return before[-1] if before else None

    def first_step_reaching(self, level: float, which: str = "gmm") -> int | None:
        values = self.iou_gmm if which == "gmm" else self.iou_baseline
        return next((s for s, v in zip(self.steps, values, strict=True) if v >= level), None)

    def summary(self) -> dict[str, float | int | None]:
        return {
            "images": self.images,
            "nodes_without_truth": self.nodes_without_truth,
            "iou_gmm_at_step_20": self.at_step(20),
            "iou_baseline_at_step_20": self.at_step(20, "baseline"),
            "first_step_gmm_iou_0.8": self.first_step_reaching(0.8),
            "first_step_baseline_iou_0.8": self.first_step_reaching(0.8, "baseline"),
            "iou_gmm_final": self.iou_gmm[-1] if self.iou_gmm else None,
            "iou_baseline_final": self.iou_baseline[-1] if self.iou_baseline else None,
        }


def run_confidence_ablation(
    store_path: Path,
    material_maps: Mapping[int, np.ndarray],
    visited: set[int],
    *,
    steps: int = 40,
    settings: Mapping[str, dict] | None = None,
) -> AblationCurve:
    """Train from scratch on the graph at `store_path` for `steps` learning steps.

    `material_maps[frame_seq]` is the ground-truth material id at a node's prediction pixels
    (H, W); `visited` the materials stood on during the mission; `settings[service]` overrides
    the trainer's, self-supervision's or inference's defaults, as in the lockstep mission.
    """
    settings = settings or {}
    _, supervision = load_service("self_supervision")
    _, trainer_module = load_service("trainer")
    _, inference = load_service("inference")
    inference_settings = inference.Settings(**settings.get("inference", {}))
    gmm = GmmThreshold(inference_settings.gmm_samples, inference_settings.seed)
    with tempfile.TemporaryDirectory(prefix="ptp-abl1-") as state:
        # A copy: the trainer's batches come from the graph as the mission left it, untouched.
        copy = Path(state) / "mission_graph.sqlite"
        shutil.copy(store_path, copy)
        graph_core = supervision.build_core(
            supervision.Settings(**{**settings.get("self_supervision", {}), "store_path": copy})
        )
        trainer = trainer_module.build_core(
            trainer_module.Settings(**{**settings.get("trainer", {}), "checkpoint_path": Path(state) / "trainer.pt"})
        )
        try:
            nodes = list(graph_core.graph.nodes.values())
            dataset = [
                (torch.from_numpy(n.features.astype(np.float32)), (n.camera.height, n.camera.width), truth)
                for n in nodes
                if (truth := _in_distribution(material_maps.get(n.frame_seq), visited)) is not None
            ]
            scored: list[tuple[int, float, float]] = []
            for _ in range(steps):
                request = trainer.tick()[0]
                batch = graph_core.answer(request)
                for out in trainer.step(Envelope(t.TRAINING_BATCH, trainer.robot, batch)):
                    if isinstance(out.message, ModelWeights) and dataset:
                        scored.append(_score(out.message, dataset, gmm, inference_settings.baseline_k))
        finally:
            trainer.close()
            graph_core.close()
    return AblationCurve(
        steps=[s for s, _, _ in scored],
        iou_gmm=[g for _, g, _ in scored],
        iou_baseline=[b for _, _, b in scored],
        images=len(dataset),
        nodes_without_truth=len(nodes) - len(dataset),
    )


def _in_distribution(material: np.ndarray | None, visited: set[int]) -> np.ndarray | None:
    if material is None:
        return None
    return np.isin(material, sorted(visited)) & (material >= 0)


@torch.no_grad()
def _score(weights: ModelWeights, dataset, gmm: GmmThreshold, baseline_k: float) -> tuple[int, float, float]:
    """The step's mean IoU over the dataset, GMM and WVN, for the weights as inference loads them."""
    net = load_weights(weights, feature_dim=dataset[0][0].shape[1]).eval()
    gmm_iou, baseline_iou = [], []
    for x, shape, truth in dataset:
        errors = pixel_reconstruction_error(net(x)[0], x).numpy().reshape(shape)
        mask, baseline = confidence_masks(
            errors, gmm, weights.supervised_error_mean, weights.supervised_error_std, baseline_k
        )
        gmm_iou.append(iou(mask.mask, truth))
        baseline_iou.append(iou(baseline.mask, truth))
    return weights.step, float(np.mean(gmm_iou)), float(np.mean(baseline_iou))


def plot_ablation(curve: AblationCurve, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(curve.steps, curve.iou_gmm, marker=".", label="GMM threshold (ours)")
    ax.plot(curve.steps, curve.iou_baseline, marker=".", label="Gaussian threshold (WVN)")
    ax.axhline(0.8, color="gray", ls="--", lw=0.8, label="target 0.8 by step 20")
    ax.axvline(20, color="gray", ls=":", lw=0.8)
    ax.set(
        xlabel="learning step",
        ylabel="confidence-mask IoU",
        ylim=(0, 1.02),
        title=f"abl1: fresh network on the mission's {curve.images} graph images",
    )
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluation.confidence_ablation", description=__doc__)
    parser.add_argument("run", type=Path, help="a `make demo` run folder (its var/ store and material maps)")
    parser.add_argument("--steps", type=int, default=40)
    args = parser.parse_args(argv)
    store, maps = args.run / "var" / "mission_graph.sqlite", args.run / "material_maps.npz"
    for path in (store, maps):
        if not path.exists():
            raise SystemExit(f"{path} does not exist: is {args.run} a `make demo` run folder?")
    with np.load(maps) as saved:
        visited = set(saved["visited"].tolist())
        material_maps = {int(k): saved[k] for k in saved.files if k != "visited"}
    curve = run_confidence_ablation(store, material_maps, visited, steps=args.steps)
    plot_ablation(curve, args.run / "confidence_ablation.png")
    print(json.dumps({**curve.summary(), "curve": asdict(curve)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
