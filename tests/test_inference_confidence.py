"""Confidence from reconstruction error: the per-image GMM threshold, its defined unimodal
fallback, and the WVN running-Gaussian baseline."""

import numpy as np
import pytest
import torch

from proto.messages import Header
from services.inference.confidence import (
    ConfidenceRule,
    GmmThreshold,
    apply_threshold,
    gaussian_threshold,
)
from services.inference.served_model import ServedModel
from services.inference.visual_network import VisualNetwork, pixel_reconstruction_error, weights_message


def _bimodal(seed=0, n_in=2000, n_out=1136):
    rng = np.random.default_rng(seed)
    e = np.concatenate([np.exp(rng.normal(np.log(0.01), 0.4, n_in)), np.exp(rng.normal(np.log(0.4), 0.7, n_out))])
    truth = np.arange(e.size) < n_in
    order = rng.permutation(e.size)
    return e[order].reshape(56, 56), truth[order].reshape(56, 56)


def test_gmm_threshold_separates_a_bimodal_error_distribution():
    errors, truth = _bimodal()
    t = GmmThreshold()(errors, fallback=None)
    assert t.bimodal
    assert 0.01 < t.value < 0.4  # between the two modes
    assert np.array_equal(t.mask, errors <= t.value)
    assert (t.mask == truth).mean() > 0.97


@pytest.mark.parametrize("seed", range(5))
def test_gmm_threshold_adapts_per_image(seed):
    # Errors ten times larger move the threshold with them: no fixed value would do.
    errors, truth = _bimodal(seed)
    low = GmmThreshold()(errors, fallback=None)
    high = GmmThreshold()(errors * 10, fallback=None)
    assert high.value == pytest.approx(10 * low.value, rel=1e-6)
    assert (high.mask == truth).mean() > 0.97


@pytest.mark.parametrize(
    "draw",
    [
        lambda rng: np.exp(rng.normal(0.0, 0.5, 3136)),  # log-normal: one Gaussian in log space
        lambda rng: rng.chisquare(3, 3136),
        lambda rng: np.abs(rng.normal(1.0, 0.2, 3136)),
        lambda rng: np.full(3136, 0.3),  # constant: an untrained network on a flat image
    ],
    ids=["lognormal", "chi2", "gaussian", "constant"],
)
def test_unimodal_errors_fall_back_as_defined(draw):
    errors = draw(np.random.default_rng(3)).reshape(56, 56)
    gmm = GmmThreshold()
    without = gmm(errors, fallback=None)
    assert not without.bimodal and without.value == 0.0 and not without.mask.any()
    fallback = float(np.median(errors))
    with_stats = gmm(errors, fallback=fallback)
    assert not with_stats.bimodal and with_stats.value == fallback
    assert np.array_equal(with_stats.mask, errors <= fallback)


def test_gmm_is_deterministic_and_subsamples(monkeypatch):
    from sklearn.mixture import GaussianMixture

    from services.inference import confidence

    fitted_sizes = []

    class Recording(GaussianMixture):
        def fit(self, X, y=None):
            fitted_sizes.append(len(X))
            return super().fit(X, y)

    monkeypatch.setattr(confidence, "GaussianMixture", Recording)
    errors, _ = _bimodal(seed=4)
    assert errors.size > 256
    a = GmmThreshold(samples=256, seed=5)(errors, None)
    assert fitted_sizes == [256], "the mixture is fitted to the subsample"
    b = GmmThreshold(samples=256, seed=5)(errors, None)
    assert a.value == b.value
    assert abs(a.value - GmmThreshold()(errors, None).value) / a.value < 0.2
    with pytest.raises(ValueError):
        GmmThreshold(samples=4)


def test_wvn_baseline_threshold():
    assert gaussian_threshold(0.1, 0.02, k=2.0) == pytest.approx(0.14)
    assert gaussian_threshold(0.1, 0.0, k=2.0) is None  # no statistics yet
    assert gaussian_threshold(1e308, 1e308, k=2.0) is None  # finite statistics, an overflowing sum
    assert gaussian_threshold(3e38, 3e38, k=2.0) is None  # a sum beyond what a message carries
    errors = np.array([[0.05, 0.13], [0.15, 0.5]])
    t = apply_threshold(errors, gaussian_threshold(0.1, 0.02, k=2.0))
    assert t.mask.tolist() == [[True, True], [False, False]]
    assert not apply_threshold(errors, None).mask.any()


def test_an_error_exactly_at_the_threshold_is_confident(monkeypatch):
    # The threshold is the error "at and below which" a pixel is trusted, for WVN and the GMM alike.
    errors = np.array([0.14, np.nextafter(0.14, 1.0), 0.1])
    assert apply_threshold(errors, 0.14).mask.tolist() == [True, False, True]
    monkeypatch.setattr(GmmThreshold, "fit", lambda self, e: 0.14)  # as if the mixture crossed there
    t = GmmThreshold()(errors, fallback=None)
    assert t.bimodal and t.mask.tolist() == [True, False, True]


def test_reconstruction_error_is_the_per_pixel_channel_mean():
    f = torch.zeros((3, 4))
    r = torch.tensor([[1.0, 1, 1, 1], [2, 0, 0, 0], [0, 0, 0, 0]])
    assert pixel_reconstruction_error(r, f).tolist() == [1.0, 1.0, 0.0]


def test_confidence_rule_gmm_wvn_and_untrained():
    errors, truth = _bimodal()
    rule = ConfidenceRule(GmmThreshold(), baseline_k=2.0)
    gmm, wvn = rule.masks(errors, 0.01, 0.004, trained=True)
    assert gmm.bimodal and (gmm.mask == truth).mean() > 0.95
    assert wvn.value == pytest.approx(0.018) and np.array_equal(wvn.mask, errors <= 0.018)
    # One population: the GMM mask is WVN's.
    flat = np.random.default_rng(1).normal(0.02, 0.001, (32, 32))
    gmm, wvn = rule.masks(flat, 0.01, 0.01, trained=True)
    assert not gmm.bimodal and gmm.value == wvn.value and np.array_equal(gmm.mask, wvn.mask)
    # Nothing supervised an untrained network: no pixel is trusted, whatever the statistics say.
    gmm, wvn = rule.masks(errors, 0.01, 0.004, trained=False)
    assert not gmm.mask.any() and not wvn.mask.any()


def test_served_model_maps_are_the_networks_per_pixel_output():
    torch.manual_seed(0)
    net = VisualNetwork(6)
    weights = weights_message(
        net,
        version=3,
        step=5,
        supervised_error_mean=0.1,
        supervised_error_std=0.02,
        header=Header(stamp_ns=0, seq=0, source="trainer"),
        run_id=7,
        run_nonce=11,
    )
    model = ServedModel.from_weights(weights, feature_dim=6)
    assert (model.run, model.version, model.error_mean, model.error_std) == ((7, 11), 3, 0.1, 0.02)
    x = torch.randn(12, 6)
    pixels = model.predict(x, (3, 4))
    recon, friction, stiffness = net.eval().predict_physical(x)
    assert all(a.shape == (3, 4) and a.dtype == np.float32 for a in (pixels.friction, pixels.stiffness, pixels.errors))
    # Row-major: pixel (r, c) is feature row 4 r + c.
    assert pixels.friction[1, 2] == pytest.approx(float(friction[6]))
    assert pixels.stiffness[2, 3] == pytest.approx(float(stiffness[11]))
    assert pixels.errors[0, 1] == pytest.approx(float(pixel_reconstruction_error(recon, x)[1]))
    assert not ServedModel.untrained(6, seed=0).masks(pixels.errors, ConfidenceRule(GmmThreshold(), 2.0))[0].mask.any()
