"""The visual network in service, with the statistics its weights came with, and the one way an
image's features become friction, stiffness, reconstruction error and confidence masks.

Inference serves through it, and so do the evaluations that score weights as inference would
(abl1, the bench's vision proxy), so what they measure is what the service does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from proto.messages import ModelWeights
from services.inference.confidence import ConfidenceRule, Threshold
from services.inference.visual_network import VisualNetwork, load_weights, pixel_reconstruction_error


@dataclass(frozen=True)
class PixelPrediction:
    """One image's per-pixel output, each (h, w) float32."""

    friction: np.ndarray
    stiffness: np.ndarray
    errors: np.ndarray  # reconstruction error, what the confidence masks threshold


class ServedModel:
    """The network in service and what came with it."""

    def __init__(
        self, net: VisualNetwork, run: tuple[int, int] | None, version: int, error_mean: float, error_std: float
    ):
        # run: (run_id, run_nonce) of the training run the weights came from, None if none.
        self.net, self.run, self.version = net.eval(), run, version
        self.error_mean, self.error_std = error_mean, error_std

    @classmethod
    def untrained(cls, feature_dim: int, seed: int) -> ServedModel:
        """Version 0: a seeded random network, served until the trainer's first weights arrive."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = VisualNetwork(feature_dim)
        return cls(net, None, 0, 0.0, 0.0)

    @classmethod
    def from_weights(cls, msg: ModelWeights, feature_dim: int) -> ServedModel:
        """The weights as inference loads them; raises WeightsRejected if they are unusable."""
        net = load_weights(msg, feature_dim=feature_dim)
        run = (msg.run_id, msg.run_nonce)
        return cls(net, run, msg.version, msg.supervised_error_mean, msg.supervised_error_std)

    def predict(self, features: torch.Tensor, shape: tuple[int, int]) -> PixelPrediction:
        """features (h * w, C), pixels in row-major order -> the image's (h, w) maps."""
        recon, friction, stiffness = self.net.predict_physical(features)
        errors = pixel_reconstruction_error(recon, features)
        return PixelPrediction(*(t.numpy().reshape(shape).astype(np.float32) for t in (friction, stiffness, errors)))

    @property
    def trained(self) -> bool:
        """Whether the weights came from the trainer (version 0 is the untrained network)."""
        return self.version > 0

    def masks(self, errors: np.ndarray, rule: ConfidenceRule) -> tuple[Threshold, Threshold]:
        """(GMM, WVN) confidence masks; an untrained network has seen no supervision, so it
        trusts no pixel."""
        return rule.masks(errors, self.error_mean, self.error_std, trained=self.trained)
