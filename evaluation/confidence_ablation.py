"""The paper's figure `abl1`: confidence-mask IoU against the learning step, on a fixed dataset.

The paper trains on a recorded outdoor dataset (82 images) and plots, as training proceeds, the
mask IoU of its GMM threshold and of WVN's Gaussian threshold. Here the dataset is the Mission
Graph a mission leaves behind: its nodes' dense features and supervision masks. Every second
node with a truth map is held out (never the newest), or with ``--hold-out contiguous`` the
older half of them, whose images lie farther from any training image; a fresh visual network is
trained from step 0 on the others by the trainer's own core, its batches served by the self-supervision core from a copy of the store, and every
weights message the trainer publishes is scored as inference would serve it: each held-out
node's image, its GMM and WVN masks (inference's own thresholds) against the truth, the pixels
of materials the robot stood on that the training nodes label.

Online, the mission's IoU by learning step mixes two things: how fast the thresholds converge,
and how fast the robot reaches new materials (which the camera sees seconds before a foot
labels them). Offline every material of the dataset is labelled from step 0, so this curve
measures the first alone, as the paper's figure does.

    python -m evaluation.confidence_ablation runs/<run>   (a `make demo` run folder)
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import tempfile
from collections.abc import Mapping
from contextlib import closing
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from evaluation import run_folder
from evaluation.mission_scorer import finite_mean, in_distribution, iou
from proto import topics as t
from proto.messages import ModelWeights
from services.inference.confidence import ConfidenceRule
from services.inference.served_model import ServedModel
from shared.codec import through_the_wire
from shared.report_numbers import three_decimals
from shared.service_core import Envelope
from shared.service_main import load_service

HOLD_OUTS = {  # which nodes with a truth map are held out and scored, in the report's words
    "alternate": "every second node with a truth map",
    "contiguous": "the older half of the nodes with a truth map",
}
DEFAULT_STEPS = 40  # the demo's curve
DEFAULT_HOLD_OUT = "alternate"  # the demo's split


@dataclass(frozen=True)
class AblationCurve:
    steps: list[int]  # learning step of each scored weights message
    iou_gmm: list[float]  # mean over the held-out images
    iou_baseline: list[float]
    # Share of the held-out images whose errors were unimodal, so that WVN's threshold made the GMM mask.
    gmm_fallback_share: list[float]
    images: int  # held-out nodes scored (of those with a ground-truth material map, as `hold_out` picks)
    training_images: int  # supervised nodes the network trained on
    nodes_without_truth: int
    frames: list[int]  # frame seq of each scored image
    node_frames: list[int]  # frame seq of every node read, training and held out
    materials: list[int]  # the truth's in-distribution materials: stood on and labelled in training
    hold_out: str = DEFAULT_HOLD_OUT  # which nodes are held out (HOLD_OUTS)

    def _series(self, which: str) -> list[float]:
        return {"gmm": self.iou_gmm, "baseline": self.iou_baseline, "gmm_fallback": self.gmm_fallback_share}[which]

    def at_step(self, step: int, which: str = "gmm") -> float | None:
        """IoU (or, with which="gmm_fallback", the fallback share) of the last weights published at
        or before `step`; None if the run stopped before it."""
        if not self.steps or self.steps[-1] < step:
            return None
        values = self._series(which)
        before = [v for s, v in zip(self.steps, values, strict=True) if s <= step]
        return before[-1] if before else None

    def step_staying_at(self, level: float, which: str = "gmm") -> int | None:
        """The first step from which the IoU never falls below `level` again (None if it ends below)."""
        values = self._series(which)
        since = None
        for s, v in zip(self.steps, values, strict=True):
            since = (since if since is not None else s) if v >= level else None
        return since

    def summary(self) -> dict[str, float | int | None]:
        return {
            "hold_out": self.hold_out,
            "images": self.images,
            "training_images": self.training_images,
            "nodes_without_truth": self.nodes_without_truth,
            "materials": self.materials,
            "iou_gmm_at_step_20": self.at_step(20),
            "iou_baseline_at_step_20": self.at_step(20, "baseline"),
            "gmm_fallback_share_at_step_20": self.at_step(20, "gmm_fallback"),
            "gmm_fallback_share_mean": float(np.mean(self.gmm_fallback_share)) if self.steps else None,
            "gmm_iou_0.8_from_step": self.step_staying_at(0.8),
            "baseline_iou_0.8_from_step": self.step_staying_at(0.8, "baseline"),
            "iou_gmm_final": self.iou_gmm[-1] if self.iou_gmm else None,
            "iou_baseline_final": self.iou_baseline[-1] if self.iou_baseline else None,
        }


@dataclass(frozen=True)
class _Image:
    frame_seq: int
    features: torch.Tensor  # (H*W, C)
    shape: tuple[int, int]
    truth: np.ndarray  # (H, W) bool


def run_confidence_ablation(
    store_path: Path,
    material_maps: Mapping[int, np.ndarray],
    visited: set[int],
    *,
    steps: int = DEFAULT_STEPS,
    settings: Mapping[str, dict] | None = None,
    hold_out: str = DEFAULT_HOLD_OUT,
) -> AblationCurve:
    """Train from scratch on the graph at `store_path` for `steps` learning steps.

    `material_maps[frame_seq]` is the ground-truth material id at a node's prediction pixels
    (H, W); `visited` the materials stood on during the mission; `settings[service]` overrides
    the trainer's, self-supervision's or inference's defaults, as in the lockstep mission;
    `hold_out` picks the scored nodes (HOLD_OUTS).
    """
    if hold_out not in HOLD_OUTS:
        raise ValueError(f"hold_out must be one of {sorted(HOLD_OUTS)}, not {hold_out!r}")
    settings = settings or {}
    _, supervision = load_service("self_supervision")
    _, trainer_module = load_service("trainer")
    _, inference = load_service("inference")
    confidence = inference.confidence_rule(inference.Settings(**settings.get("inference", {})))
    with tempfile.TemporaryDirectory(prefix="ptp-abl1-") as state:
        # A consistent copy (the store is in WAL mode): batches come from the graph as the mission
        # left it, and the mission's store is not touched.
        copy = Path(state) / "mission_graph.sqlite"
        with closing(sqlite3.connect(store_path)) as source, closing(sqlite3.connect(copy)) as target:
            source.backup(target)
        graph_core = supervision.build_core(
            supervision.Settings(**{**settings.get("self_supervision", {}), "store_path": copy})
        )
        trainer_settings = trainer_module.Settings(
            **{**settings.get("trainer", {}), "checkpoint_path": Path(state) / "trainer.pt"}
        )
        trainer = trainer_module.build_core(trainer_settings)
        # The trainer trains as its own process would (its torch threads), the caller keeps theirs.
        with trainer_settings.process_configured():
            try:
                nodes, dataset, materials = _dataset(graph_core.graph, material_maps, visited, hold_out)
                training = len(graph_core.graph.supervised_nodes())
                scored: list[tuple[int, float, float, float]] = []
                # A batch whose every update is skipped is no step: bound the queries too.
                while dataset and trainer.step_count < steps and trainer.requests < 2 * steps:
                    (request,) = trainer.tick()
                    batch = graph_core.answer(through_the_wire(request, request=True))
                    for out in trainer.step(through_the_wire(Envelope(t.TRAINING_BATCH, trainer.robot, batch))):
                        if isinstance(out.message, ModelWeights):
                            weights = through_the_wire(out).message
                            scored.append(_score(weights, dataset, confidence))
            finally:
                trainer.close()
                graph_core.close()
    return AblationCurve(
        steps=[s for s, _, _, _ in scored],
        iou_gmm=[g for _, g, _, _ in scored],
        iou_baseline=[b for _, _, b, _ in scored],
        gmm_fallback_share=[f for _, _, _, f in scored],
        images=len(dataset),
        training_images=training,
        nodes_without_truth=sum(n.frame_seq not in material_maps for n in nodes),
        frames=[image.frame_seq for image in dataset],
        node_frames=[n.frame_seq for n in nodes],
        materials=materials,
        hold_out=hold_out,
    )


def held_out_nodes(with_truth: list, newest_id: int, hold_out: str) -> list:
    """Which of the nodes with a truth map (in mission order) are held out: every second one, or
    the older half; never the newest, which the graph's batches key on."""
    picked = with_truth[1::2] if hold_out == "alternate" else with_truth[: len(with_truth) // 2]
    return [n for n in picked if n.id != newest_id]


def _dataset(graph, material_maps: Mapping[int, np.ndarray], visited: set[int], hold_out: str):
    """Split the graph's nodes the network can read (MissionGraph.readable_nodes, as the graph's
    batches) into training and held-out images (held_out_nodes). Held-out nodes leave the graph's memory, so the
    network never trains on them; they are scored. The truth's materials: those stood on that
    the training nodes label (a material seen only in evicted nodes has no label here).
    Returns (the readable nodes, the held-out images, the materials)."""
    if not graph.supervised_nodes():
        return [], [], []
    nodes = graph.readable_nodes()
    with_truth = [n for n in nodes if n.frame_seq in material_maps]
    held_out = held_out_nodes(with_truth, max(graph.nodes), hold_out)
    for n in held_out:
        del graph.nodes[n.id]  # memory only: the copied store keeps it
    labelled = set()
    for n in graph.supervised_nodes():
        if n.frame_seq in material_maps:
            labelled |= set(np.unique(material_maps[n.frame_seq].ravel()[n.labelled_pixels()]).tolist())
    materials = sorted(labelled & set(visited))
    images = [
        _Image(
            n.frame_seq,
            torch.from_numpy(n.features.astype(np.float32)),
            (n.camera.height, n.camera.width),
            in_distribution(material_maps[n.frame_seq], materials),
        )
        for n in held_out
    ]
    if not graph.supervised_nodes():  # everything labelled was held out: nothing to train on
        return nodes, [], materials
    return nodes, images, materials


def _score(weights: ModelWeights, dataset: list[_Image], confidence: ConfidenceRule) -> tuple[int, float, float, float]:
    """The step's mean IoU over the held-out images, GMM and WVN, for the weights as inference
    serves them, and the share of images whose GMM mask fell back to WVN's threshold."""
    model = ServedModel.from_weights(weights, dataset[0].features.shape[1])
    gmm_iou, baseline_iou, fallbacks = [], [], 0
    for image in dataset:
        mask, baseline = model.masks(model.predict(image.features, image.shape).errors, confidence)
        gmm_iou.append(iou(mask.mask, image.truth))
        baseline_iou.append(iou(baseline.mask, image.truth))
        fallbacks += not mask.bimodal
    # An image whose truth and mask are both empty has no IoU (NaN): it is left out of the mean.
    return weights.step, finite_mean(gmm_iou), finite_mean(baseline_iou), fallbacks / len(dataset)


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
        title=f"abl1: fresh network, {curve.training_images} graph images; IoU on {curve.images} held out "
        f"({curve.hold_out})",
    )
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluation.confidence_ablation", description=__doc__)
    parser.add_argument("run", type=Path, help="a `make demo` run folder (its Mission Graph and material maps)")
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS)
    parser.add_argument(
        "--hold-out",
        choices=sorted(HOLD_OUTS),
        default=DEFAULT_HOLD_OUT,
        help="; ".join(f"{k}: {v}" for k, v in HOLD_OUTS.items()),
    )
    args = parser.parse_args(argv)
    store = run_folder.graph_store(args.run)
    if not store.exists():
        raise SystemExit(f"{store} does not exist: is {args.run} a `make demo` run folder?")
    try:
        material_maps, visited = run_folder.load_material_maps(args.run)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(str(e)) from None
    curve = run_confidence_ablation(store, material_maps, visited, steps=args.steps, hold_out=args.hold_out)
    # The report's own figure is the demo's run (alternate, DEFAULT_STEPS); other runs get their own name.
    hold_out = "" if args.hold_out == DEFAULT_HOLD_OUT else f"_{args.hold_out}"
    steps = "" if args.steps == DEFAULT_STEPS else f"_{args.steps}steps"
    figure = args.run / f"confidence_ablation{hold_out}{steps}.png"
    plot_ablation(curve, figure)
    summary = curve.summary()
    print(json.dumps({**summary, "curve": asdict(curve)}, indent=1))
    print(
        f"abl1 ({args.hold_out}): IoU at step 20 {three_decimals(summary['iou_gmm_at_step_20'])} "
        f"(WVN {three_decimals(summary['iou_baseline_at_step_20'])}; GMM fell back to WVN's threshold on "
        f"{three_decimals(summary['gmm_fallback_share_at_step_20'])} of images), "
        f">= 0.8 from step {summary['gmm_iou_0.8_from_step']}; "
        f"wrote {figure}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
