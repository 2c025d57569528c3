"""Process replay: each service core, fed a recorded input stream, reproduces its reference."""

from __future__ import annotations

import numpy as np

from evaluation.process_replay import fixture, replay_settings, replay_through
from proto import keys
from proto import messages as m
from shared.codec import decode
from shared.mcap_recording import read_recording


def _replay(service: str, tmp_path) -> list[tuple[tuple[str, m.Message], tuple[str, m.Message]]]:
    """(output, reference) pairs, keys and stamps checked equal."""
    reference_path = fixture(service, "reference")
    assert reference_path.exists(), "fixtures missing: run `python -m evaluation.process_replay record`"
    replayed = replay_through(service, fixture(service, "input"), replay_settings(service, tmp_path))
    outputs = [(k, decode(f, keys.topic_of(k)[1].message, k)) for k, f in replayed]
    reference = [(k, msg) for _t, k, msg in read_recording(reference_path)]
    assert len(outputs) == len(reference)
    for (k_out, out), (k_ref, ref) in zip(outputs, reference, strict=True):
        assert k_out == k_ref and type(out) is type(ref)
        assert out.header.stamp_ns == ref.header.stamp_ns and out.header.frame_id == ref.header.frame_id
    return [(o[1], r[1]) for o, r in zip(outputs, reference, strict=True)]


def test_decoder_replay_matches_reference(tmp_path):
    pairs = _replay("decoder", tmp_path)
    assert len(pairs) > 100
    labels = 0
    for out, ref in pairs:
        if isinstance(ref, m.DecoderEstimate):
            assert out.valid == ref.valid
            np.testing.assert_allclose(out.friction, ref.friction, atol=1e-4, equal_nan=False)
            np.testing.assert_allclose(out.stiffness, ref.stiffness, atol=1e-3, equal_nan=False)
        else:
            assert isinstance(ref, m.FootholdLabel) and out.foot == ref.foot
            np.testing.assert_allclose(out.position_world, ref.position_world, atol=1e-6, equal_nan=False)
            assert abs(out.friction - ref.friction) < 1e-4 and abs(out.stiffness - ref.stiffness) < 1e-3
            assert out.radius == ref.radius
            labels += 1
    assert labels > 0


def test_inference_replay_matches_reference(tmp_path):
    pairs = _replay("inference", tmp_path)
    trained = 0
    for out, ref in pairs:
        if isinstance(ref, m.DenseFeatures):
            np.testing.assert_allclose(out.features.to_numpy(), ref.features.to_numpy(), atol=2e-3, equal_nan=False)
            continue
        assert isinstance(ref, m.DensePrediction) and out.model_version == ref.model_version
        trained += ref.model_version > 0
        np.testing.assert_allclose(out.friction.to_numpy(), ref.friction.to_numpy(), atol=1e-4, equal_nan=False)
        np.testing.assert_allclose(out.stiffness.to_numpy(), ref.stiffness.to_numpy(), atol=1e-3, equal_nan=False)
        np.testing.assert_allclose(
            out.reconstruction_error.to_numpy(), ref.reconstruction_error.to_numpy(), rtol=1e-3, atol=1e-7
        )
        assert abs(out.threshold - ref.threshold) <= 1e-3 * abs(ref.threshold) + 1e-7
        # Only pixels whose error lies at the threshold itself could flip between platforms.
        for name in ("confidence", "confidence_baseline"):
            flipped = getattr(out, name).to_numpy() != getattr(ref, name).to_numpy()
            assert flipped.mean() <= 0.01, name
    assert trained >= 10  # the trainer's weights in the stream were hot-swapped in


def test_self_supervision_replay_matches_reference(tmp_path):
    pairs = _replay("self_supervision", tmp_path)
    assert len(pairs) > 100
    *stats, (batch, batch_ref) = pairs
    for out, ref in stats:
        assert isinstance(ref, m.GraphStats)
        assert out.model_dump(exclude={"header"}) == ref.model_dump(exclude={"header"})
    assert ref.supervised_node_count >= 1 and ref.labelled_pixels > 0
    # What it serves: the batch its graph answers to the replay's fixed query.
    assert isinstance(batch_ref, m.TrainingBatch) and batch_ref.features.shape[0] > 0
    assert (batch.node_count, batch.supervised_node_count) == (batch_ref.node_count, batch_ref.supervised_node_count)
    for name in ("features", "labels", "context_features"):
        np.testing.assert_allclose(getattr(batch, name).to_numpy(), getattr(batch_ref, name).to_numpy(), atol=1e-6)
