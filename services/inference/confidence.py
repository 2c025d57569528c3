"""Which pixels to trust: anomaly detection on the visual network's reconstruction error (Sec. III-C).

- ``GmmThreshold``: per image, a 2-component Gaussian mixture (scikit-learn, full covariance) is
  fitted to the pixels' errors; pixels of the low-error component are confident. The threshold is
  where the two weighted component densities cross between the component means, so no parameter
  is tuned. The errors are standardised first (an affine change of units the mixture follows
  exactly) so the covariance regulariser means the same at every error scale. Raw errors, as in
  the paper: log errors did no better in an in-process closed loop on the outdoor mission (mask
  IoU 0.88 vs 0.90 after 80 learning steps).
- ``gaussian_threshold``: the WVN baseline (Frey et al. 2023), mean + k * std of the errors on
  supervised pixels, statistics the trainer keeps and ships in ModelWeights.

Unimodal errors (as before training, or an image that is all one kind of terrain): when the
fitted mixture density has a single mode there are not two populations to separate, and the
GMM threshold falls back to the baseline threshold if the model has supervised statistics,
otherwise no pixel is confident.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture

from proto.messages import FLOAT32_MAX

FLOAT32_SPREAD = 1e-5  # relative spread below which errors differ only by float32 rounding
_DENSITY_GRID = 257  # points between the two means when counting the mixture's modes


def gaussian_threshold(mean: float, std: float, k: float) -> float | None:
    """WVN's threshold mean + k * std, or None when there are no statistics yet (std == 0) or
    none that make a number a message can carry (statistics whose sum leaves float32's range)."""
    threshold = mean + k * std
    return threshold if std > 0 and abs(threshold) <= FLOAT32_MAX else None


@dataclass(frozen=True)
class Threshold:
    value: float  # error at and below which a pixel is confident; 0 with an empty mask
    mask: np.ndarray  # bool, the shape of the errors
    bimodal: bool  # whether the GMM found two populations (False: the fallback decided)


def apply_threshold(errors: np.ndarray, threshold: float | None) -> Threshold:
    if threshold is None:
        return Threshold(0.0, np.zeros(errors.shape, dtype=bool), False)
    return Threshold(float(threshold), errors <= threshold, False)


@dataclass(frozen=True)
class ConfidenceRule:
    """How inference turns an image's errors into its (GMM, WVN) masks: the GMM falls back to
    WVN's threshold when the errors are unimodal; an untrained network's masks are empty."""

    gmm: GmmThreshold
    baseline_k: float

    def masks(
        self, errors: np.ndarray, error_mean: float, error_std: float, *, trained: bool
    ) -> tuple[Threshold, Threshold]:
        if not trained:
            empty = apply_threshold(errors, None)
            return empty, empty
        wvn = gaussian_threshold(error_mean, error_std, self.baseline_k)
        return self.gmm(errors, fallback=wvn), apply_threshold(errors, wvn)


class GmmThreshold:
    """Per-image GMM threshold; fits on at most ``samples`` pixels drawn with a fixed seed."""

    def __init__(self, samples: int = 1024, seed: int = 0):
        if samples < 16:
            raise ValueError("the GMM needs at least 16 samples")
        self.samples, self.seed = samples, seed

    def fit(self, errors: np.ndarray) -> float | None:
        """The error where the two components cross, or None when the mixture is unimodal."""
        e = errors[np.isfinite(errors)].ravel().astype(np.float64)
        if e.size > self.samples:
            e = np.random.default_rng(self.seed).choice(e, self.samples, replace=False)
        # Errors equal up to float32 rounding (one uniform colour) are one population: a mixture
        # fitted to rounding noise would split the image at random.
        if e.size < 16 or float(np.ptp(e)) <= FLOAT32_SPREAD * float(np.abs(e).max()):
            return None
        centre, scale = float(e.mean()), float(e.std())
        z = (e - centre) / scale
        gmm = GaussianMixture(2, covariance_type="full", random_state=self.seed, reg_covar=1e-6)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            gmm.fit(z[:, None])
        order = np.argsort(gmm.means_[:, 0])
        w, mu, var = gmm.weights_[order], gmm.means_[order, 0], gmm.covariances_[order, 0, 0]
        if not _two_modes(w, mu, var):
            return None
        crossing = _crossing(w, mu, var)
        return None if crossing is None else centre + scale * crossing

    def __call__(self, errors: np.ndarray, fallback: float | None) -> Threshold:
        value = self.fit(errors)
        if value is None:
            return apply_threshold(errors, fallback)
        return Threshold(value, errors <= value, True)


def _weighted_log_density(x: np.ndarray, w: np.ndarray, mu: np.ndarray, var: np.ndarray) -> np.ndarray:
    """log(w_i N(x; mu_i, var_i)) for each component: (..., 2)."""
    x = x[..., None]
    return np.log(w) - 0.5 * np.log(2 * np.pi * var) - 0.5 * (x - mu) ** 2 / var


def _two_modes(w: np.ndarray, mu: np.ndarray, var: np.ndarray) -> bool:
    """Whether the mixture density has two modes. Left of the lower mean both components rise
    and right of the upper one both fall, so every mode lies between the means."""
    if mu[1] - mu[0] <= 0:
        return False
    x = np.linspace(mu[0], mu[1], _DENSITY_GRID)
    p = np.exp(_weighted_log_density(x, w, mu, var)).sum(axis=1)
    d = np.diff(p)
    peaks = int(d[0] < 0) + int(d[-1] > 0) + int(np.sum((d[:-1] > 0) & (d[1:] <= 0)))
    return peaks >= 2


def _crossing(w: np.ndarray, mu: np.ndarray, var: np.ndarray) -> float | None:
    """The x in [mu_lo, mu_hi] where the two weighted densities are equal (a quadratic)."""
    a = 0.5 / var[1] - 0.5 / var[0]
    b = mu[0] / var[0] - mu[1] / var[1]
    c = 0.5 * mu[1] ** 2 / var[1] - 0.5 * mu[0] ** 2 / var[0] + np.log(w[0] / w[1]) - 0.5 * np.log(var[0] / var[1])
    # a x^2 + b x + c = 0 is log(w0 N0) - log(w1 N1) = 0.
    roots = [-c / b] if abs(a) < 1e-12 else [r.real for r in np.roots([a, b, c]) if abs(r.imag) < 1e-9]
    inside = [float(r) for r in roots if mu[0] <= r <= mu[1]]
    return min(inside) if inside else None
