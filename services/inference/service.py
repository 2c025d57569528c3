"""Settings and wiring of the inference service."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from services.inference.confidence import ConfidenceRule, GmmThreshold
from services.inference.dinov2_backbone import load_dinov2
from services.inference.features import Dinov2Extractor, FeatureExtractor, FilterBankExtractor, check_sizes
from services.inference.inference_core import InferenceCore
from shared.service_core import ServiceCore
from shared.settings import TorchServiceSettings, service_config


class Settings(TorchServiceSettings):
    model_config = service_config("inference")

    backend: Literal["filterbank", "dinov2"] = Field(
        default="filterbank", description="dense feature backbone: weight-free filter bank, or DINOv2 ViT-S/14"
    )
    dinov2_path: Path | None = Field(
        default=None,
        description="DINOv2 checkpoint file or torch hub directory; default <torch hub dir>/checkpoints",
    )
    resize: int = Field(default=224, ge=14, le=2048, description="short image side after resizing, px")
    crop: int = Field(default=224, ge=14, le=2048, description="centre-crop size, px (DINOv2: a multiple of 14)")
    resolution: int = Field(default=56, ge=4, le=512, description="prediction (feature map) size, px")
    gmm_samples: int = Field(default=1024, ge=16, description="pixels the per-image GMM is fitted to")
    baseline_k: float = Field(default=2.0, gt=0, description="WVN baseline threshold: mean + k * std")
    # Half the bytes on the bus and in the Mission Graph (DINOv2 at 56 x 56: 2.4 MB a frame, not
    # 4.8). The trainer learns on the rounded features; float16's relative rounding (5e-4) is far
    # below the reconstruction errors the confidence mask tells apart.
    features_dtype: Literal["float16", "float32"] = Field(
        default="float16", description="dtype of the feature maps published to the Mission Graph"
    )
    seed: int = Field(default=0, ge=0)

    @model_validator(mode="after")
    def _sizes_that_nest(self) -> Settings:
        check_sizes(self.resize, self.crop, self.resolution)  # the extractors' own check, at start
        return self

    @model_validator(mode="after")
    def _dinov2_path_only_for_dinov2(self) -> Settings:
        # The filter bank has no weights: a path given with it would be ignored without a word.
        if self.backend != "dinov2" and "dinov2_path" in self.model_fields_set:
            raise ValueError(
                f"dinov2_path is given but backend is {self.backend}, which reads no checkpoint: "
                "set backend to dinov2 or leave dinov2_path out"
            )
        return self


def build_extractor(settings: Settings) -> FeatureExtractor:
    geometry = {"resize": settings.resize, "crop": settings.crop, "out": settings.resolution}
    if settings.backend == "dinov2":
        return Dinov2Extractor(load_dinov2(settings.dinov2_path), **geometry)
    return FilterBankExtractor(**geometry)


def confidence_rule(settings: Settings) -> ConfidenceRule:
    return ConfidenceRule(GmmThreshold(settings.gmm_samples, settings.seed), settings.baseline_k)


def build_core(settings: Settings) -> ServiceCore:
    return InferenceCore(
        build_extractor(settings),
        robot=settings.robot,
        confidence=confidence_rule(settings),
        seed=settings.seed,
        features_dtype=settings.features_dtype,
    )
