"""Settings and wiring of the self-supervision service."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from services.self_supervision.graph_store import GraphStore
from services.self_supervision.mission_graph import Eviction, MissionGraph
from services.self_supervision.self_supervision_core import MAX_NODE_PIXELS, SelfSupervisionCore
from shared.service_core import ServiceCore
from shared.settings import ServiceSettings, service_config


class Settings(ServiceSettings):
    model_config = service_config("self_supervision")

    d_main: float = Field(
        default=1.0, gt=0, description="new node when the camera moved farther than this, m (0.2 indoors)"
    )
    d_reproj: float = Field(default=5.0, gt=0, description="a foothold labels nodes whose camera is within this, m")
    max_nodes: int = Field(default=40, ge=1, description="nodes kept; one more evicts by `eviction`")
    eviction: Eviction = "oldest"
    max_footholds: int = Field(default=20_000, ge=1, description="footholds kept for nodes added later; oldest evicted")
    max_node_pixels: int = Field(
        default=MAX_NODE_PIXELS, ge=1, description="feature maps with more pixels than this are refused, not stored"
    )
    store_path: Path = Path("var/self_supervision/mission_graph.sqlite")


def build_core(settings: Settings) -> ServiceCore:
    graph = MissionGraph(
        GraphStore(settings.store_path),
        d_main=settings.d_main,
        d_reproj=settings.d_reproj,
        max_nodes=settings.max_nodes,
        eviction=settings.eviction,
        max_footholds=settings.max_footholds,
    )
    return SelfSupervisionCore(graph, robot=settings.robot, max_node_pixels=settings.max_node_pixels)
