"""The self-supervision task (Sec. III-D): fills the Mission Graph from dense features and
foothold labels, and serves training batches to the trainer over the bus.

Graph statistics carry the stamp of the input they follow; training batches the newest input
stamp the core has seen (the graph's data time).
"""

from __future__ import annotations

import logging

import numpy as np

from proto import topics as t
from proto.arrays import NDArray
from proto.messages import DenseFeatures, FootholdLabel, GraphStats, Message, TrainingBatch, TrainingBatchRequest
from proto.topics import Topic
from services.self_supervision.mission_graph import MissionGraph
from shared.service_core import Envelope, HeaderFactory, ServiceCore

log = logging.getLogger(__name__)

# A node's labels cost 24 bytes a pixel in memory (and its features are kept too), max_nodes times.
MAX_NODE_PIXELS = 512 * 512


class SelfSupervisionCore(ServiceCore):
    name = "self_supervision"

    def __init__(self, graph: MissionGraph, robot: str, max_node_pixels: int = MAX_NODE_PIXELS):
        self.graph = graph
        self.robot = robot
        self.max_node_pixels = max_node_pixels
        self.refused_frames = 0
        self._headers = HeaderFactory(self.name)
        # Data time: the newest stamp of its inputs (an input whose source started over counts
        # from its restart); before any input, the stamp of the node stored last. Not the largest
        # stamp: each run of the mission counts from 0, and an earlier, longer one's nodes may stay.
        self._newest: dict[Topic, int] = {}
        newest = graph.newest_node()
        self._stored_ns = newest.stamp_ns if newest is not None else 0
        self._served = 0
        if graph.nodes:  # what a restart goes on from, as the trainer says of its checkpoint
            log.info(
                "resumed the Mission Graph with %d nodes (%d supervised), the last stored at %d ns",
                len(graph.nodes),
                len(graph.supervised_nodes()),
                self._stored_ns,
            )

    @property
    def data_time_ns(self) -> int:
        return max(self._newest.values()) if self._newest else self._stored_ns  # a real stamp may be 0

    def source_restarted(self, envelope: Envelope) -> None:
        # The graph's data time follows the new stream once every input has started over; its
        # nodes are kept.
        self._newest.pop(envelope.topic, None)

    def step(self, envelope: Envelope) -> list[Envelope]:
        msg = envelope.message
        if not isinstance(msg, DenseFeatures | FootholdLabel):  # before its stamp moves the graph's data time
            raise TypeError(f"self_supervision does not read {type(msg).__name__}")
        self._newest[envelope.topic] = max(self._newest.get(envelope.topic, 0), msg.header.stamp_ns)
        if isinstance(msg, DenseFeatures):
            pixels = msg.camera.width * msg.camera.height
            if pixels > self.max_node_pixels:
                if not self.refused_frames:  # once: a misconfigured inference sends every frame so
                    log.warning(
                        "feature map of %d x %d pixels is above max_node_pixels (%d): refused, and later ones too",
                        msg.camera.width,
                        msg.camera.height,
                        self.max_node_pixels,
                    )
                self.refused_frames += 1
                return []
            if self.graph.add_features(msg) is None:
                return []
        else:
            self.graph.add_foothold(msg)
        return [Envelope(t.GRAPH_STATS, self.robot, self.graph_stats(msg.header.stamp_ns))]

    def graph_stats(self, stamp_ns: int) -> GraphStats:
        return GraphStats(
            header=self._headers.make(t.GRAPH_STATS, stamp_ns),
            node_count=len(self.graph.nodes),
            supervised_node_count=len(self.graph.supervised_nodes()),
            foothold_count=len(self.graph.footholds),
            labelled_pixels=self.graph.labelled_pixel_count(),
        )

    def answer(self, envelope: Envelope) -> Message | None:
        request = envelope.message
        if envelope.topic != t.TRAINING_BATCH or not isinstance(request, TrainingBatchRequest):
            return None
        batch = self.graph.sample_batch(np.random.default_rng(request.seed), request.max_nodes, request.max_pixels)
        self._served += 1
        return TrainingBatch(
            header=self._headers.make(t.TRAINING_BATCH, self.data_time_ns),
            features=NDArray.from_numpy(batch.features),
            labels=NDArray.from_numpy(batch.labels),
            context_features=NDArray.from_numpy(batch.context_features),
            node_count=batch.node_count,
            supervised_node_count=batch.supervised_node_count,
        )

    def state(self) -> str:
        return "running" if self.graph.nodes else "waiting"

    def status_detail(self) -> dict[str, float | int | str]:
        return {
            "nodes": len(self.graph.nodes),
            "supervised_nodes": len(self.graph.supervised_nodes()),
            "footholds": len(self.graph.footholds),
            "labelled_pixels": self.graph.labelled_pixel_count(),
            "world_frames": len({n.frame_id for n in self.graph.nodes.values()}),
            "batches_served": self._served,
            "refused_frames": self.refused_frames,
        }

    def close(self) -> None:
        self.graph.close()
