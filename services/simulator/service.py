"""Settings and wiring of the simulator service."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from proto.messages import INT64_MAX, check_aspect
from services.simulator.simulation import Simulation
from services.simulator.simulator_core import CameraSettings, SimulatorCore
from shared.service_core import ServiceCore
from shared.settings import ServiceSettings, service_config


class Settings(ServiceSettings):
    model_config = service_config("simulator")

    scenario: Literal["random", "whiteboard", "foam", "outdoor"] = Field(
        default="outdoor", description="terrain and command schedule (see services.simulator.scenarios)"
    )
    seed: int = Field(default=0, ge=0, le=INT64_MAX, description="terrain layout, materials and random commands")
    camera: bool = Field(default=True, description="render the onboard camera")
    camera_hz: float = Field(default=5.0, gt=0, le=50.0, description="frames per simulated second")
    camera_width: int = Field(default=224, ge=16, le=1024, description="px")
    camera_height: int = Field(default=224, ge=16, le=1024, description="px")
    camera_depth: bool = Field(default=True, description="publish the depth image with each frame")

    @model_validator(mode="after")
    def _publishable_camera(self) -> Settings:
        check_aspect(self.camera_width, self.camera_height)  # CameraModel's rule, at start, not on every frame
        return self


def build_core(settings: Settings) -> ServiceCore:
    camera = CameraSettings(
        settings.camera, settings.camera_hz, settings.camera_width, settings.camera_height, settings.camera_depth
    )
    return SimulatorCore(Simulation(settings.scenario, settings.seed, visual=settings.camera), settings.robot, camera)
