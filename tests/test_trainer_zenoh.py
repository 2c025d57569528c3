"""Trainer and self-supervision exchange training batches over real Zenoh peers on loopback: the
self-supervision service runs as its own process (`python -m services.self_supervision`), fed
over Zenoh, and the trainer's runner queries it for batches and trains on them."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from proto import keys
from proto import topics as t
from proto.messages import DenseFeatures, GraphStats, ModelWeights, TrainingStats
from services.self_supervision.synthetic_mission import SyntheticMission
from services.trainer.service import Settings, build_core
from shared.codec import decode, encode
from shared.service_runner import ServiceRunner
from shared.service_table import spec
from tests.zenoh_peers import free_port, peer, peer_env

ROOT = Path(__file__).resolve().parents[1]
ROBOT = "r1"


def wait_for(cond, timeout_s: float = 20.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return False


def test_trainer_trains_on_batches_from_the_self_supervision_process(tmp_path):
    graph_port, trainer_port = free_port(), free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.self_supervision",
            "--robot",
            ROBOT,
            "--d-main",
            "0.05",
            "--store-path",
            str(tmp_path / "graph.sqlite"),
        ],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT), **peer_env(graph_port, [trainer_port])},
    )
    bus = peer(trainer_port, [graph_port])
    received: dict[str, list] = {"graph": [], "stats": [], "weights": []}
    lock = threading.Lock()

    def collect(name, message_type):
        def on_sample(key, payload):
            with lock:
                received[name].append(decode(payload, message_type, key))

        return on_sample

    bus.subscribe(keys.pattern(t.GRAPH_STATS, ROBOT), collect("graph", GraphStats))
    bus.subscribe(keys.pattern(t.TRAINING_STATS, ROBOT), collect("stats", TrainingStats))
    bus.subscribe(keys.pattern(t.WEIGHTS, ROBOT), collect("weights", ModelWeights))
    core = build_core(Settings(robot=ROBOT, checkpoint_path=tmp_path / "ckpt.pt", publish_every=3))
    runner = ServiceRunner(core, spec("trainer"), bus, Settings(robot=ROBOT))
    runner.start()
    try:
        assert wait_for(lambda: keys.liveliness(ROBOT, "self_supervision") in bus.alive(keys.liveliness_pattern()))
        runner.run_ticks(1)
        assert core.state() == "waiting"  # an empty graph has nothing to train on

        messages = list(SyntheticMission(feature_dim=16, size=32).messages(6.0))
        frames = [m for m in messages if isinstance(m, DenseFeatures)]
        footholds = [m for m in messages if not isinstance(m, DenseFeatures)]
        # Frames travel latest-only: send each once the previous one is a node.
        for i, frame in enumerate(frames):
            bus.put(keys.key(t.DENSE_FEATURES, ROBOT), encode(frame), t.DENSE_FEATURES.qos)
            assert wait_for(lambda n=i + 1: received["graph"] and received["graph"][-1].node_count == n)
        for foothold in footholds:
            bus.put(keys.key(t.FOOTHOLD, ROBOT), encode(foothold), t.FOOTHOLD.qos)
        assert wait_for(lambda: received["graph"][-1].foothold_count == len(footholds))
        assert received["graph"][-1].supervised_node_count > 0

        runner.run_ticks(6)
        assert core.state() == "running" and core.step_count == 6
        assert wait_for(lambda: len(received["stats"]) == 6 and len(received["weights"]) == 2)
        stats = received["stats"]
        assert all(s.batch_pixels > 0 for s in stats)
        assert [w.version for w in received["weights"]] == [1, 2]
    finally:
        runner.close()
        core.close()
        bus.close()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(20)
    assert rc == 0
