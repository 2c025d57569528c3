"""The learning loop: trainer <-> self-supervision over real Zenoh (the self-supervision service
as its own process), the trainer step by batch size, and the cost of projecting one foothold.

Features are DINOv2-sized (384 channels) at the inference service's default 56 x 56, the
Mission Graph at its reference size of 40 nodes.
"""

from __future__ import annotations

import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from proto import topics as t
from proto.arrays import NDArray
from proto.messages import DenseFeatures, FootholdLabel, Header, TrainingBatch
from services.self_supervision.foothold_projector import footprint_pixels, footprint_rim
from services.self_supervision.graph_store import GraphStore
from services.self_supervision.mission_graph import MissionGraph
from services.self_supervision.synthetic_mission import GraphFeeder, SyntheticMission
from services.trainer.service import Settings, build_core
from shared.loopback_peers import free_port, peer, service_process
from shared.service_core import Envelope
from shared.service_runner import ServiceRunner
from shared.service_table import spec

ROBOT = "bench"
FEATURE_DIM, SIZE, NODES = 384, 56, 40
LOOP_STEPS = 40


def _say(text: str) -> None:
    print(f"[bench_learning] {text}", file=sys.stderr, flush=True)


def _mission() -> tuple[list[DenseFeatures], list[FootholdLabel]]:
    # Frames 0.1 m apart with d_main 0.05: every frame a node, 40 nodes in 8 s.
    messages = list(SyntheticMission(feature_dim=FEATURE_DIM, size=SIZE).messages(NODES / 5.0))
    frames = [m for m in messages if isinstance(m, DenseFeatures)]
    return frames, [m for m in messages if isinstance(m, FootholdLabel)]


def learning_loop(workdir: Path) -> list[tuple[str, str, str]]:
    graph_port, trainer_port = free_port(), free_port()
    args = [
        "--robot",
        ROBOT,
        "--d-main",
        "0.05",
        "--store-path",
        str(workdir / "graph.sqlite"),
        "--log-level",
        "WARNING",
    ]
    proc = service_process("services.self_supervision", args, graph_port, [trainer_port])
    bus = peer(trainer_port, [graph_port])
    feeder = GraphFeeder(bus, ROBOT)
    settings = Settings(robot=ROBOT, checkpoint_path=workdir / "ckpt.pt")
    core = build_core(settings)
    runner = ServiceRunner(core, spec("trainer"), bus, settings)
    runner.start()
    rows = []
    try:
        feeder.handshake()
        frames, footholds = _mission()
        g = feeder.feed([*frames, *footholds])
        _say(f"graph: {g.node_count} nodes, {g.supervised_node_count} supervised, {g.labelled_pixels} labelled px")
        runner.run_ticks(3)  # warm-up: first network, first allocations
        before = core.status_detail()["step"]
        t0 = time.perf_counter()
        runner.run_ticks(LOOP_STEPS)
        elapsed = time.perf_counter() - t0
        # Training steps, not ticks: a tick whose query got no batch trains nothing.
        trained = core.status_detail()["step"] - before
        if trained != LOOP_STEPS:
            raise RuntimeError(f"learning loop: {trained} training steps in {LOOP_STEPS} ticks")
        rate = trained / elapsed
        _say(f"learning loop: {trained} training steps in {elapsed:.2f} s = {rate:.1f} Hz")
        pixels = settings.batch_pixels
        rows.append(
            (
                f"learning loop over Zenoh (C={FEATURE_DIM}, <= {pixels} px + context, query + step)",
                ">= 4 Hz",
                f"{rate:.1f} Hz ({1e3 / rate:.0f} ms/step)",
            )
        )
    finally:
        runner.close()
        core.close()
        bus.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
    return rows


def trainer_step(workdir: Path) -> list[tuple[str, str, str]]:
    rng = np.random.default_rng(0)
    rows = []
    for pixels in (1024, 2048, 4096, 8192):
        core = build_core(
            Settings(
                robot=ROBOT, checkpoint_path=workdir / f"step{pixels}.pt", checkpoint_every=10**9, publish_every=10**9
            )
        )
        x = rng.normal(size=(pixels, FEATURE_DIM)).astype(np.float32)
        y = np.column_stack([rng.uniform(0, 1, pixels), rng.uniform(1, 10, pixels)]).astype(np.float32)
        batch = Envelope(
            t.TRAINING_BATCH,
            ROBOT,
            TrainingBatch(
                header=Header(stamp_ns=0, seq=0, source="bench"),
                features=NDArray.from_numpy(x),
                labels=NDArray.from_numpy(y),
                context_features=NDArray.from_numpy(x),
                node_count=40,
                supervised_node_count=40,
            ),
        )
        core.step(batch)
        times = []
        for _ in range(10):
            t0 = time.perf_counter()
            core.step(batch)
            times.append(time.perf_counter() - t0)
        ms = 1e3 * statistics.median(times)
        _say(f"trainer step, {pixels} px: {ms:.1f} ms")
        rows.append((f"trainer step alone, {pixels} px (C={FEATURE_DIM}, 1 thread)", "(report)", f"{ms:.1f} ms"))
    return rows


def projection(workdir: Path) -> list[tuple[str, str, str]]:
    frames, footholds = _mission()
    graph = MissionGraph(GraphStore(workdir / "projection.sqlite"), d_main=0.05, max_nodes=NODES)
    node_times = []
    for frame in frames:
        t0 = time.perf_counter()
        graph.add_features(frame)
        node_times.append(time.perf_counter() - t0)
    pinholes = [n.pinhole for n in graph.nodes.values()]
    # Footholds ahead of the last camera: inside d_reproj of most nodes, visible in many.
    rng = np.random.default_rng(0)
    x0 = max(float(n.position[0]) for n in graph.nodes.values())
    points = np.column_stack([x0 + rng.uniform(0.3, 3.0, 200), rng.uniform(-0.3, 0.3, 200), np.zeros(200)])
    t0 = time.perf_counter()
    for p in points:
        rim = footprint_rim(p, 0.03)  # once per foothold, as the graph does
        for pinhole in pinholes:
            footprint_pixels(pinhole, p, 0.03, rim)
    per_node = (time.perf_counter() - t0) / (len(points) * len(pinholes))
    write_times, labelled = [], 0
    for k, p in enumerate(points):
        label = FootholdLabel(
            header=Header(stamp_ns=10**10 + k, seq=k, source="bench"),
            foot=k % 4,
            position_world=p.tolist(),
            friction=0.5,
            stiffness=5.0,
            radius=0.03,
        )
        t0 = time.perf_counter()
        labelled += graph.add_foothold(label)
        write_times.append(time.perf_counter() - t0)
    graph.close()
    per_foothold = statistics.mean(write_times)
    _say(
        f"projection: {per_node * 1e6:.0f} us per node; foothold into {len(pinholes)} nodes incl. commit "
        f"{per_foothold * 1e3:.2f} ms ({labelled / len(points):.0f} px labelled per foothold); "
        f"node insert {1e3 * statistics.median(node_times):.1f} ms"
    )
    return [
        ("foothold projection per node (polygon fill; rim once per foothold)", "(report)", f"{per_node * 1e6:.0f} us"),
        (
            f"foothold write into a {len(pinholes)}-node graph (project + SQLite commit)",
            "(report)",
            f"{per_foothold * 1e3:.2f} ms",
        ),
        (
            f"node insert (C={FEATURE_DIM}, {SIZE}x{SIZE}, SQLite commit)",
            "(report)",
            f"{1e3 * statistics.median(node_times):.1f} ms",
        ),
    ]


def run() -> list[tuple[str, str, str]]:
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        rows = projection(workdir)
        rows += trainer_step(workdir)
        rows += learning_loop(workdir)
    return rows


if __name__ == "__main__":
    for row in run():
        print(" | ".join(row))
