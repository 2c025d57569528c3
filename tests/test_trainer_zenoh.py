"""Trainer and self-supervision exchange training batches over real Zenoh peers on loopback: the
self-supervision service runs as its own process (`python -m services.self_supervision`), fed
over Zenoh, and the trainer's runner queries it for batches and trains on them."""

import signal
import threading
from pathlib import Path

from proto import keys
from proto import topics as t
from proto.messages import ModelWeights, TrainingStats
from services.self_supervision.synthetic_mission import GraphFeeder, SyntheticMission
from services.trainer.service import Settings, build_core
from shared.codec import decode
from shared.loopback_peers import free_port, peer, service_process, wait_for
from shared.service_runner import ServiceRunner
from shared.service_table import spec

ROOT = Path(__file__).resolve().parents[1]
ROBOT = "r1"


def test_trainer_trains_on_batches_from_the_self_supervision_process(tmp_path):
    graph_port, trainer_port = free_port(), free_port()
    args = ["--robot", ROBOT, "--d-main", "0.05", "--store-path", str(tmp_path / "graph.sqlite")]
    proc = service_process("services.self_supervision", args, graph_port, [trainer_port])
    bus = peer(trainer_port, [graph_port])
    received: dict[str, list] = {"stats": [], "weights": []}
    lock = threading.Lock()

    def collect(name, message_type):
        def on_sample(key, payload):
            with lock:
                received[name].append(decode(payload, message_type, key))

        return on_sample

    bus.subscribe(keys.pattern(t.TRAINING_STATS, ROBOT), collect("stats", TrainingStats))
    bus.subscribe(keys.pattern(t.WEIGHTS, ROBOT), collect("weights", ModelWeights))
    feeder = GraphFeeder(bus, ROBOT)
    core = build_core(Settings(robot=ROBOT, checkpoint_path=tmp_path / "ckpt.pt", publish_every=3))
    runner = ServiceRunner(core, spec("trainer"), bus, Settings(robot=ROBOT))
    runner.start()
    try:
        feeder.handshake()
        runner.run_ticks(1)
        assert core.state() == "waiting"  # a graph without nodes has nothing to train on

        messages = list(SyntheticMission(feature_dim=16, size=32).messages(6.0))
        graph = feeder.feed(messages)
        assert graph.node_count == 30 and graph.supervised_node_count > 0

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
