"""Inference end to end at 224 x 224: decode the camera frame, features, network, GMM and baseline
confidence, encode both outputs; for the weight-free default backbone and DINOv2 ViT-S/14 (random
weights of the full-size model, written to a local checkpoint: the same cost as the real one).
The service runs torch on one thread (the stack shares two cores), so that is what is timed.

Also the measurement behind the default backbone: on frames rendered along the outdoor
mission's loop, a network trained on the near ground of the walked materials (ground-truth
labels, frames of the first half) is scored on the second half: confidence-mask IoU against the
walked-material mask, and friction error on confident pixels. Exact labels make it optimistic and
near-ground-only labels pessimistic against the closed loop (decoder labels, reprojected footholds).
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from proto import topics as t
from proto.arrays import NDArray
from proto.messages import CameraFrame, CameraModel, Header, ModelWeights, Pose, TrainingBatch
from services.inference.dinov2_backbone import CHECKPOINT_NAME, Dinov2Backbone
from services.inference.service import Settings, build_core
from services.inference.visual_network import VisualNetwork, weights_message
from services.simulator.textures import render
from shared.codec import decode, encode
from shared.service_core import Envelope

SIZE = 224
FRAMES = {"filterbank": 60, "dinov2": 12}


def _image(seed: int) -> np.ndarray:
    """Ground of two materials below scenery, as the onboard camera sees a scene."""

    def tile(family: str, s: int) -> np.ndarray:
        return np.tile(render(family, s), (2, 2, 1))[:SIZE, :SIZE]

    img = tile("brick", seed).copy()
    img[80:, :112] = tile("grass", seed)[80:, :112]
    img[80:, 112:] = tile("gravel", seed)[80:, 112:]
    return img


def _frame(seq: int) -> bytes:
    cam = CameraModel(
        width=SIZE,
        height=SIZE,
        fx=200.0,
        fy=200.0,
        cx=(SIZE - 1) / 2,
        cy=(SIZE - 1) / 2,
        T_world_camera=[float(v) for v in np.eye(4).ravel()],
    )
    frame = CameraFrame(
        header=Header(stamp_ns=(seq + 1) * 200_000_000, seq=seq, source="simulator"),
        image=NDArray.from_numpy(_image(seq)),
        camera=cam,
        pose=Pose(position=[0.0, 0.0, 0.5], orientation_xyzw=[0.0, 0.0, 0.0, 1.0]),
    )
    return encode(frame)


def _measure(settings: Settings, frames: int) -> tuple[list[float], dict, int]:
    with settings.process_configured():  # its torch threads, as the service runs
        core = build_core(settings)
        torch.manual_seed(1)
        weights = weights_message(
            VisualNetwork(core.extractor.feature_dim),
            version=1,
            step=1,
            supervised_error_mean=0.05,
            supervised_error_std=0.02,
            header=Header(stamp_ns=0, seq=0, source="trainer"),
        )
        core.step(Envelope(t.WEIGHTS, settings.robot, weights))  # trained-model path: GMM and baseline both run
        payloads = [_frame(i) for i in range(frames + 2)]
        times = []
        for i, payload in enumerate(payloads):
            t0 = time.perf_counter()
            frame = decode(payload, CameraFrame, "bench")
            outputs = core.step(Envelope(t.CAMERA, settings.robot, frame))
            sizes = [sum(len(part) for part in encode(e.message)) for e in outputs]
            if i >= 2:  # the first frames warm up allocators and kernels
                times.append(time.perf_counter() - t0)
        return times, core.status_detail(), sizes[0]


def _rows(label: str, settings: Settings, frames: int, target_hz: str) -> list[tuple[str, str, str]]:
    print(f"inference bench: {label}, {frames} frames ...", file=sys.stderr)
    times, detail, feature_bytes = _measure(settings, frames)
    mean = statistics.fmean(times)
    p95 = sorted(times)[int(0.95 * (len(times) - 1))]
    split = f"features {detail['features_ms']:.0f} / network {detail['network_ms']:.0f} / GMM {detail['confidence_ms']:.1f} ms"
    print(f"  {1 / mean:.1f} Hz, mean {mean * 1e3:.1f} ms, p95 {p95 * 1e3:.1f} ms ({split})", file=sys.stderr)
    return [
        (
            f"inference {label}: rate 224² end to end, {settings.torch_threads} thread(s)",
            target_hz,
            f"{1 / mean:.1f} Hz",
        ),
        (f"inference {label}: latency mean / p95", "(report)", f"{mean * 1e3:.1f} / {p95 * 1e3:.1f} ms ({split})"),
        (
            f"inference {label}: DenseFeatures per frame (Mission Graph node)",
            "(report)",
            f"{feature_bytes / 1e6:.2f} MB",
        ),
    ]


PROXY_FRAMES, PROXY_STEPS_BETWEEN, PROXY_TRAIN_STEPS = 60, 100, 50
NEAR_ROWS = (
    40  # of the 56 rows of inference's default resolution: supervision only where footholds land, near the robot
)


def _train_like_the_trainer(x: np.ndarray, y: np.ndarray, context: np.ndarray) -> ModelWeights:
    """The weights the trainer core, on its defaults, publishes after PROXY_TRAIN_STEPS steps, each on
    a batch of its size drawn from the supervised pixels ``x`` (labels ``y``)."""
    from services.trainer.service import Settings as TrainerSettings
    from services.trainer.service import build_core as build_trainer

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory(prefix="ptp-bench-proxy-") as state:
        settings = TrainerSettings(
            robot="bench",
            checkpoint_path=Path(state) / "trainer.pt",
            publish_every=PROXY_TRAIN_STEPS,
            checkpoint_every=10**9,
        )
        trainer = build_trainer(settings)
        try:
            for step in range(PROXY_TRAIN_STEPS):
                pick = rng.integers(0, len(x), settings.batch_pixels)
                batch = TrainingBatch(
                    header=Header(stamp_ns=step, seq=step, source="bench"),
                    features=NDArray.from_numpy(x[pick]),
                    labels=NDArray.from_numpy(y[pick]),
                    context_features=NDArray.from_numpy(context[rng.integers(0, len(context), settings.batch_pixels)]),
                    node_count=PROXY_FRAMES // 2,
                    supervised_node_count=PROXY_FRAMES // 2,
                )
                published = [o.message for o in trainer.step(Envelope(t.TRAINING_BATCH, "bench", batch))]
        finally:
            trainer.close()
    (weights,) = [m for m in published if isinstance(m, ModelWeights)]
    return weights


def _vision_proxy_rows() -> list[tuple[str, str, str]]:
    from evaluation.mission_scorer import finite_mean, iou, truth_at_prediction_pixels
    from services.inference.served_model import ServedModel
    from services.inference.service import build_extractor, confidence_rule
    from services.simulator.materials import BY_NAME
    from services.simulator.scenarios import OUTDOOR_WALKED
    from services.simulator.simulation import Simulation
    from services.simulator.simulator_core import camera_model

    print(f"inference bench: rendering {PROXY_FRAMES} outdoor frames ...", file=sys.stderr)
    sim = Simulation("outdoor", seed=0, visual=True)
    inference = Settings()  # the service's defaults: the filter bank, its GMM and WVN thresholds
    ext, out = build_extractor(inference), (inference.resolution, inference.resolution)
    feats, labels, walked, materials = [], [], [], []
    walked_ids = [BY_NAME[n].id for n in OUTDOOR_WALKED]
    try:
        for _ in range(PROXY_FRAMES):
            for _ in range(PROXY_STEPS_BETWEEN):
                sim.step()
            cap = sim.capture(SIZE, SIZE)
            # The pixels the mission scorer takes the truth from (the full-resolution one each ray hits).
            full = camera_model(cap)
            truth_pixels = truth_at_prediction_pixels(ext.geometry(SIZE, SIZE).camera(full), full, cap.body_ids.shape)
            friction, stiffness, material = (a[truth_pixels] for a in sim.terrain.labels_of_bodies(cap.body_ids))
            feats.append(ext(cap.rgb).reshape(ext.feature_dim, -1).T)
            labels.append(np.stack((friction.ravel(), stiffness.ravel()), axis=1).astype(np.float32))
            walked.append(np.isin(material, walked_ids))
            materials.append(material.ravel())
    finally:
        sim.close()
    half = PROXY_FRAMES // 2
    near = np.zeros(out, bool)
    near[NEAR_ROWS:] = True
    sup = [
        (f[(w & near).ravel()], y[(w & near).ravel()])
        for f, y, w in zip(feats[:half], labels[:half], walked[:half], strict=True)
    ]
    x = np.concatenate([a for a, _ in sup])
    y = np.concatenate([b for _, b in sup])
    context = np.concatenate(feats[:half])
    weights = _train_like_the_trainer(x, y, context)
    model, confidence = ServedModel.from_weights(weights, ext.feature_dim), confidence_rule(inference)
    # Patches of one material draw their friction from a range, and look alike. For comparison with
    # the network's error: the error of predicting each material's mean friction over the training
    # half, on the same held-out pixels (not evaluation.mission_scorer.appearance_floor, which uses
    # the means over the scored pixels themselves).
    train_m, train_f = np.concatenate(materials[:half]), np.concatenate([y[:, 0] for y in labels[:half]])
    material_mean = {m: float(np.nanmean(train_f[train_m == m])) for m in walked_ids if (train_m == m).any()}
    iou_gmm, iou_wvn, fric_err, known_err, floor_err = [], [], [], [], []
    for f, lab, truth, mat in zip(feats[half:], labels[half:], walked[half:], materials[half:], strict=True):
        pixels = model.predict(torch.from_numpy(f), out)
        gmm_mask, wvn_mask = model.masks(pixels.errors, confidence)
        mask = gmm_mask.mask
        iou_gmm.append(iou(mask, truth))
        iou_wvn.append(iou(wvn_mask.mask, truth))
        ok = mask.ravel() & np.isfinite(lab[:, 0])
        fric_err.extend(np.abs(pixels.friction.ravel()[ok] - lab[ok, 0]))
        known = ok & np.isin(mat, list(material_mean))
        known_err.extend(np.abs(pixels.friction.ravel()[known] - lab[known, 0]))
        floor_err.extend(np.abs(np.array([material_mean[m] for m in mat[known]]) - lab[known, 0]))
    print(f"  GMM IoU {finite_mean(iou_gmm):.3f}, WVN IoU {finite_mean(iou_wvn):.3f}", file=sys.stderr)
    return [
        (
            "vision proxy (filterbank, rendered outdoor): GMM mask IoU",
            "(closed loop: >= 0.82)",
            f"{finite_mean(iou_gmm):.3f}",
        ),
        ("vision proxy: WVN baseline (mean + 2 std) mask IoU", "(report)", f"{finite_mean(iou_wvn):.3f}"),
        (
            "vision proxy: friction error on GMM-confident pixels",
            "(closed loop: <= 0.05)",
            f"{np.mean(fric_err):.3f}",
        ),
        (
            # Materials walked in the first half only: the means exist there, and the floor compares.
            "vision proxy: friction error there, on walked materials: network / first-half material means",
            "(report)",
            f"{np.mean(known_err):.3f} / {np.mean(floor_err):.3f}",
        ),
    ]


def run() -> list[tuple[str, str, str]]:
    torch.set_num_threads(1)  # as the service runs; also makes the proxy's training reproducible
    rows = _vision_proxy_rows()
    rows += _rows("filterbank (default)", Settings(), FRAMES["filterbank"], ">= 10 Hz")
    with tempfile.TemporaryDirectory() as hub:
        torch.manual_seed(0)
        vits14 = Dinov2Backbone(patch_size=14, embed_dim=384, depth=12, mlp_hidden=1536, pos_grid=37)
        (Path(hub) / "checkpoints").mkdir()
        torch.save(vits14.state_dict(), Path(hub) / "checkpoints" / CHECKPOINT_NAME)
        rows += _rows(
            "DINOv2 ViT-S/14", Settings(backend="dinov2", dinov2_path=Path(hub)), FRAMES["dinov2"], "(report)"
        )
        rows += _rows(
            "DINOv2 ViT-S/14",
            Settings(backend="dinov2", dinov2_path=Path(hub), torch_threads=2),
            FRAMES["dinov2"],
            "(report)",
        )
    return rows


if __name__ == "__main__":
    for row in run():
        print(" | ".join(row))
