"""Process replay: the decoder core, fed a recorded simulator stream, reproduces its reference."""

from __future__ import annotations

import numpy as np

from evaluation.process_replay import FIXTURES, replay_through
from proto import keys
from proto import messages as m
from shared.codec import decode
from shared.mcap_recording import read_recording

INPUT = FIXTURES / "decoder_input.mcap"
REFERENCE = FIXTURES / "decoder_reference.mcap"


def test_decoder_replay_matches_reference():
    assert REFERENCE.exists(), "fixtures missing: run `python -m evaluation.process_replay record`"
    outputs = [(k, decode(f, keys.topic_of(k)[1].message, k)) for k, f in replay_through("decoder", INPUT)]
    reference = [(k, msg) for _t, k, msg in read_recording(REFERENCE)]
    assert len(outputs) == len(reference) > 100
    labels = 0
    for (k_out, out), (k_ref, ref) in zip(outputs, reference, strict=True):
        assert k_out == k_ref
        assert out.header.stamp_ns == ref.header.stamp_ns
        if isinstance(ref, m.DecoderEstimate):
            assert out.valid == ref.valid
            np.testing.assert_allclose(out.friction, ref.friction, atol=1e-4)
            np.testing.assert_allclose(out.stiffness, ref.stiffness, atol=1e-3)
        else:
            assert isinstance(ref, m.FootholdLabel) and out.foot == ref.foot
            np.testing.assert_allclose(out.position_world, ref.position_world, atol=1e-6)
            assert abs(out.friction - ref.friction) < 1e-4
            labels += 1
    assert labels > 0
