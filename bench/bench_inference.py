"""Inference end to end at 224 x 224: decode the camera frame, features, network, GMM and baseline
confidence, encode both outputs; for the weight-free default backbone and DINOv2 ViT-S/14 (random
weights of the full-size model, written to a local checkpoint: the same cost as the real one).

The service runs torch on one thread (the stack shares two cores), so that is what is timed.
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
from proto.messages import CameraFrame, CameraModel, Header, Pose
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
        sizes = [len(encode(e.message)) for e in outputs]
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


def run() -> list[tuple[str, str, str]]:
    rows = _rows("filterbank (default)", Settings(), FRAMES["filterbank"], ">= 10 Hz")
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
    torch.set_num_threads(1)
    return rows


if __name__ == "__main__":
    for row in run():
        print(" | ".join(row))
