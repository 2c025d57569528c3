"""Decoder service settings and wiring."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal

import torch
from pydantic import Field

from services.decoder import stable_contact
from services.decoder.decoder_core import CoreParams, DecoderCore
from services.decoder.streaming_twin import StreamingTwin
from services.decoder.twin_estimator import TwinEstimator
from shared.settings import ServiceSettings, service_config

log = logging.getLogger(__name__)

SHIPPED_MODELS = Path(__file__).resolve().parents[2] / "models" / "decoder"


class Settings(ServiceSettings):
    model_config = service_config("decoder")

    friction_checkpoint: Path = SHIPPED_MODELS / "friction.pt"
    stiffness_checkpoint: Path = SHIPPED_MODELS / "stiffness.pt"
    control_period_s: float = Field(default=0.02, gt=0)
    gap_factor: float = Field(default=1.5, ge=1.0, description="a stamp gap above gap_factor periods resets the window")
    min_valid_steps: int = Field(default=50, ge=1, description="window length from which estimates are valid")
    contact_window: int = Field(default=stable_contact.WINDOW, ge=1)
    contact_min: int = Field(default=stable_contact.MIN_IN, ge=1)
    label_period_steps: int = Field(
        default=5, ge=1, description="while stable, one foothold label per foot every N steps"
    )
    foot_radius_m: float = Field(default=0.02, gt=0, le=0.5, description="A1 toe radius")
    torch_threads: int = Field(default=1, ge=1)
    runtime: Literal["compiled", "torch"] = Field(
        default="compiled",
        description="compiled: the numba streaming twin; torch: the batch model on every window (the reference)",
    )


def build_core(settings: Settings) -> DecoderCore:
    torch.set_num_threads(settings.torch_threads)
    params = CoreParams(
        period_ns=round(settings.control_period_s * 1e9),
        gap_factor=settings.gap_factor,
        min_valid_steps=settings.min_valid_steps,
        contact_window=settings.contact_window,
        contact_min=settings.contact_min,
        label_period_steps=settings.label_period_steps,
        foot_radius_m=settings.foot_radius_m,
    )
    twin = TwinEstimator.load(settings.friction_checkpoint, settings.stiffness_checkpoint)
    estimator: StreamingTwin | TwinEstimator = twin
    if settings.runtime == "compiled":
        try:
            estimator = StreamingTwin(twin.friction, twin.stiffness)
        except ValueError as e:
            log.warning("the compiled twin does not support these networks (%s): running them in torch", e)
    return DecoderCore(estimator, params)
