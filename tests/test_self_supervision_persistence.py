"""The Mission Graph survives kill -9 of the process writing it: every write it acknowledged is
there, and the reopened graph equals a clean replay of the acknowledged inputs."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from proto import keys
from proto import topics as t
from proto.messages import DenseFeatures, GraphStats
from services.self_supervision.graph_store import GraphStore
from services.self_supervision.mission_graph import MissionGraph
from services.self_supervision.synthetic_mission import SyntheticMission
from shared.codec import decode, encode
from tests.zenoh_peers import free_port, peer, peer_env

ROOT = Path(__file__).resolve().parents[1]
GRAPH = {"max_nodes": 6, "d_main": 0.5}
MISSION = {"feature_dim": 8, "size": 24}

WRITER = f"""
import sys
from proto.messages import DenseFeatures
from services.self_supervision.graph_store import GraphStore
from services.self_supervision.mission_graph import MissionGraph
from services.self_supervision.synthetic_mission import SyntheticMission
g = MissionGraph(GraphStore(sys.argv[1]), **{GRAPH!r})
for i, msg in enumerate(SyntheticMission(**{MISSION!r}).messages(600.0)):
    (g.add_features if isinstance(msg, DenseFeatures) else g.add_foothold)(msg)
    print(i, flush=True)
"""


def replay(path: Path, count: int) -> MissionGraph:
    g = MissionGraph(GraphStore(path), **GRAPH)
    for i, msg in enumerate(SyntheticMission(**MISSION).messages(600.0)):
        if i >= count:
            break
        (g.add_features if isinstance(msg, DenseFeatures) else g.add_foothold)(msg)
    return g


def same_graph(a: MissionGraph, b: MissionGraph) -> bool:
    if set(a.nodes) != set(b.nodes) or list(a.footholds) != list(b.footholds):
        return False
    return all(
        np.array_equal(a.nodes[i].features, b.nodes[i].features)
        and np.array_equal(a.nodes[i].supervision_mask(), b.nodes[i].supervision_mask(), equal_nan=True)
        and a.nodes[i].camera == b.nodes[i].camera
        for i in a.nodes
    )


def test_kill_9_loses_no_node_or_label(tmp_path):
    path = tmp_path / "graph.sqlite"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    acked = -1
    try:
        while acked < 160:  # past several evictions (6 nodes) and many footholds
            line = proc.stdout.readline()
            assert line, "writer exited early"
            acked = int(line)
        proc.send_signal(signal.SIGKILL)
        rest, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    acked = max([acked, *(int(x) for x in rest.split())])

    survivor = MissionGraph(GraphStore(path), **GRAPH)
    try:
        assert len(survivor.nodes) == GRAPH["max_nodes"] and survivor.labelled_pixel_count() > 0
        # The write in flight at the kill either committed whole or not at all.
        matches = []
        for count in (acked + 1, acked + 2):
            ref_path = tmp_path / f"replay{count}.sqlite"
            ref = replay(ref_path, count)
            matches.append(same_graph(survivor, ref))
            ref.close()
        assert any(matches)
    finally:
        survivor.close()


def test_kill_9_of_the_service_process_keeps_every_acknowledged_write(tmp_path):
    """The service publishes GraphStats after each committed write: whatever it announced
    before a kill -9 is in the store when it is reopened."""
    path = tmp_path / "graph.sqlite"
    graph_port, feeder_port = free_port(), free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.self_supervision",
            "--robot",
            "r1",
            "--d-main",
            "0.05",
            "--max-nodes",
            "6",
            "--store-path",
            str(path),
            "--log-level",
            "WARNING",
        ],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT), **peer_env(graph_port, [feeder_port])},
    )
    bus = peer(feeder_port, [graph_port])
    announced: list[GraphStats] = []
    bus.subscribe(keys.pattern(t.GRAPH_STATS, "r1"), lambda k, p: announced.append(decode(p, GraphStats, k)))
    try:
        deadline = time.monotonic() + 20
        while keys.liveliness("r1", "self_supervision") not in bus.alive(keys.liveliness_pattern()):
            assert time.monotonic() < deadline, "service did not come up"
        messages = SyntheticMission(**MISSION).messages(600.0)
        while len(announced) < 60:
            msg = next(messages)
            topic = t.DENSE_FEATURES if isinstance(msg, DenseFeatures) else t.FOOTHOLD
            bus.put(keys.key(topic, "r1"), encode(msg), topic.qos)
            time.sleep(0.01)  # frames are latest-only: give each a chance to be stored
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
        bus.close()
    last = announced[-1]
    survivor = MissionGraph(GraphStore(path), **GRAPH)
    try:
        assert len(survivor.footholds) >= last.foothold_count
        assert len(survivor.nodes) >= last.node_count
        assert survivor.labelled_pixel_count() >= last.labelled_pixels > 0
    finally:
        survivor.close()
