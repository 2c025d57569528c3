"""Decoder service settings and wiring."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal

from pydantic import Field

from services.decoder.decoder_core import CoreParams, DecoderCore
from services.decoder.streaming_twin import StreamingTwin
from services.decoder.twin_estimator import TwinEstimator
from shared.settings import TorchServiceSettings, service_config

log = logging.getLogger(__name__)

SHIPPED_MODELS = Path(__file__).resolve().parents[2] / "models" / "decoder"


class Settings(TorchServiceSettings):
    model_config = service_config("decoder")

    friction_checkpoint: Path = SHIPPED_MODELS / "friction.pt"
    stiffness_checkpoint: Path = SHIPPED_MODELS / "stiffness.pt"
    # The core's parameters, defaults from CoreParams; the period is given in seconds here.
    control_period_s: float = Field(default=CoreParams.period_ns / 1e9, gt=0)
    gap_factor: float = Field(
        default=CoreParams.gap_factor, ge=1.0, description="a stamp gap above gap_factor periods resets the window"
    )
    min_valid_steps: int = Field(
        default=CoreParams.min_valid_steps, ge=1, description="window length from which estimates are valid"
    )
    contact_window: int = Field(default=CoreParams.contact_window, ge=1)
    contact_min: int = Field(default=CoreParams.contact_min, ge=1)
    label_period_steps: int = Field(
        default=CoreParams.label_period_steps,
        ge=1,
        description="while stable, one foothold label per foot every N steps",
    )
    foot_radius_m: float = Field(default=CoreParams.foot_radius_m, gt=0, le=0.5, description="A1 toe radius")
    runtime: Literal["compiled", "torch"] = Field(
        default="compiled",
        description="compiled: the numba streaming twin; torch: the batch model on every window (the reference)",
    )


def build_core(settings: Settings) -> DecoderCore:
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
            estimator = StreamingTwin(twin.friction, twin.stiffness, twin.height_pattern)
        except ValueError as e:
            log.warning("the compiled twin does not support these networks (%s): running them in torch", e)
    return DecoderCore(estimator, params)
