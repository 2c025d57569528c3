"""Settings and wiring of the trainer service."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator
from pydantic_settings import NoDecode

from services.inference.visual_network import HIDDEN, MAX_WIDTH
from services.trainer.checkpoint import CheckpointFile
from services.trainer.trainer_core import TrainerConfig, TrainerCore
from shared.service_core import ServiceCore
from shared.settings import TorchServiceSettings, service_config

# What VisualNetwork builds: a width it refuses would fail every batch instead of the start.
Width = Annotated[int, Field(gt=0, le=MAX_WIDTH)]


class Settings(TorchServiceSettings):
    model_config = service_config("trainer")

    learning_rate: float = Field(default=1e-3, gt=0)
    weight_decay: float = Field(default=1e-3, ge=0)
    # The paper's 0.1 balances its loss for 384-d DINOv2 features; the balance depends on the
    # features' scale, and the paper chose it by grid search. With the filter-bank features,
    # on a 100 s outdoor graph, 0.1 predicted asphalt's labels (mean 0.87) as 0.79 and grass's
    # (0.66) as 0.71; 0.5 fits them (0.84, 0.67) with as good a mask (lockstep IoU 0.87 vs 0.86).
    prediction_weight: float = Field(
        default=0.5, gt=0, lt=1, description="w_pred of the loss (paper: 0.1); the reconstruction's is 1 - w_pred"
    )
    # The paper's 100. With self-supervision's default of 40 nodes kept, a batch holds every
    # supervised node, and a step's randomness is the draw of batch_pixels pixels among them.
    batch_nodes: int = Field(default=100, gt=0, le=1000, description="supervised nodes sampled per step (paper: 100)")
    batch_pixels: int = Field(default=2048, gt=0, le=1_000_000, description="supervised pixels per step, at most")
    # NoDecode: PTP_TRAINER_HIDDEN reaches _widths_from_text as written, not as JSON only.
    # The paper's sizes, kept with the 14-d filter-bank features too, though its 32 then compresses
    # nothing: trained briefly and with weight decay the network does not reach the identity, and
    # narrower ones did the same, within noise, in make bench's vision proxy (GMM mask IoU 0.870 at 128,32,128,
    # 0.873 at 64,8,64 and at 32,4,32; friction error 0.063, 0.062, 0.064).
    hidden: Annotated[tuple[Width, Width, Width], NoDecode] = Field(
        default=HIDDEN,
        description="visual network hidden layers, as 128,32,128 or [128,32,128] (paper: 128,32,128 for 384-d DINOv2)",
    )
    # Measured in the lockstep outdoor mission: the mask IoU at learning steps 16-25 was 0.21 with
    # 4 updates per step and 0.62 with 16 (32 did no better).
    updates_per_step: int = Field(default=16, ge=1, le=64, description="minibatch Adam updates per learning step")
    publish_every: int = Field(default=2, ge=1, description="publish weights every N steps")
    checkpoint_every: int = Field(default=10, ge=1, description="checkpoint every N steps (and on close)")
    error_momentum: float = Field(default=0.1, gt=0, le=1, description="running supervised-error statistics")
    # Batch requests carry seed + requests made, a message counter (int64): room for 2**62 requests.
    seed: int = Field(default=0, ge=0, le=2**62)
    checkpoint_path: Path = Path("var/trainer/checkpoint.pt")

    @field_validator("hidden", mode="before")
    @classmethod
    def _widths_from_text(cls, value):
        # The CLI's form (64,16,64) and JSON's ([64,16,64]) alike; Width then checks each one.
        if isinstance(value, str):
            widths = value.strip().removeprefix("[").removesuffix("]").split(",")
            if len(widths) != 3:
                raise ValueError(f"three widths, as 128,32,128 or [128,32,128], not {value!r}")
            return widths
        return value


def build_core(settings: Settings) -> ServiceCore:
    # Every TrainerConfig field is a setting of the same name.
    config = TrainerConfig(**{f.name: getattr(settings, f.name) for f in fields(TrainerConfig)})
    return TrainerCore(config, robot=settings.robot, checkpoints=CheckpointFile(settings.checkpoint_path))
