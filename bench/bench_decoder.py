"""Decoder latency: ms per robot per 50 Hz step (target <= 1 ms), single stream and 64 robots batched."""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from proto import topics
from services.decoder.decoder_core import DecoderCore
from services.decoder.episode_replay import episode_messages
from services.decoder.physical_decoder import DecoderConfig, PhysicalDecoder
from services.decoder.service import Settings
from services.decoder.synthetic_dataset import write_dataset
from services.decoder.twin_estimator import TwinEstimator
from shared.service_core import Envelope

SAMPLES_PER_FOOT = 52  # the simulator's Miki-2022 ring pattern
TARGET_MS = 1.0
ROBOTS = 64


def _estimator(extero_dim: int) -> tuple[TwinEstimator, str]:
    settings = Settings()
    if settings.friction_checkpoint.exists() and settings.stiffness_checkpoint.exists():
        return TwinEstimator.load(settings.friction_checkpoint, settings.stiffness_checkpoint), "shipped checkpoints"
    cfg = DecoderConfig(proprio_dim=60, extero_dim=extero_dim)
    return TwinEstimator(PhysicalDecoder(cfg), PhysicalDecoder(cfg)), "paper-size untrained nets"


def _timed(fn, repeats: int) -> float:
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats * 1e3


def run() -> list[tuple[str, str, str]]:
    torch.set_num_threads(1)
    estimator, which = _estimator(4 * SAMPLES_PER_FOOT)
    samples = estimator.extero_dim // 4
    with tempfile.TemporaryDirectory() as tmp:
        write_dataset(Path(tmp), steps=300, seeds={"train": [1]}, samples_per_foot=samples)
        pairs = list(episode_messages(next((Path(tmp) / "train").glob("*.h5"))))
    print(f"bench_decoder: {which}, {samples} height samples per foot, 1 torch thread", file=sys.stderr)

    core = DecoderCore(estimator)
    envelopes = [
        e for p, h in pairs for e in (Envelope(topics.PROPRIOCEPTION, "r", p), Envelope(topics.HEIGHT_SAMPLES, "r", h))
    ]
    for e in envelopes[:120]:  # fill the window and warm up
        core.step(e)
    rest = iter(envelopes[120:])
    steps = (len(envelopes) - 120) // 2
    core_ms = _timed(lambda: (core.step(next(rest)), core.step(next(rest))), steps)
    print(f"  service core, one robot: {core_ms:.2f} ms/step over {steps} steps", file=sys.stderr)

    rng = np.random.default_rng(0)
    T = estimator.history

    def windows(b):
        return (
            rng.normal(size=(b, T, estimator.proprio_dim)).astype(np.float32),
            rng.normal(0, 0.01, size=(b, T, estimator.extero_dim)).astype(np.float32),
            np.ones((b, T), bool),
        )

    one, many = windows(1), windows(ROBOTS)
    estimator.estimate(*one)
    single_ms = _timed(lambda: estimator.estimate(*one), 50)
    estimator.estimate(*many)
    batch_ms = _timed(lambda: estimator.estimate(*many), 10)
    per_robot = batch_ms / ROBOTS
    print(f"  networks only: {single_ms:.2f} ms for 1 robot, {batch_ms:.1f} ms for {ROBOTS}", file=sys.stderr)
    return [
        ("decoder ms/robot/step, 1 robot (service core, both nets)", f"<= {TARGET_MS} ms", f"{core_ms:.2f} ms"),
        ("decoder ms/robot/step, 1 robot (nets only)", f"<= {TARGET_MS} ms", f"{single_ms:.2f} ms"),
        (f"decoder ms/robot/step, {ROBOTS} robots batched", f"<= {TARGET_MS} ms", f"{per_robot:.2f} ms"),
        (
            f"decoder throughput, {ROBOTS} robots batched",
            f">= {ROBOTS * 50} robot-steps/s (all at 50 Hz)",
            f"{1e3 * ROBOTS / batch_ms:.0f} robot-steps/s",
        ),
    ]


if __name__ == "__main__":
    for row in run():
        print(" | ".join(row))
