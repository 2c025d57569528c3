"""Round trips for every message, and the decoding path under hostile input."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from proto import messages as m
from proto.arrays import NDArray
from shared.codec import DecodeError, Frame, decode, encode
from tests.message_samples import sample

ALL = m.ALL_MESSAGES


def _equal(a, b) -> bool:
    # NaN-safe comparison: equal encodings
    return encode(a) == encode(b)


def test_every_message_has_a_sample():
    assert {type(sample(t)) for t in ALL} == set(ALL)


@pytest.mark.parametrize("message_type", ALL, ids=lambda t: t.__name__)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), size=st.integers(1, 12))
def test_round_trip(message_type, seed, size):
    msg = sample(message_type, seed, size)
    back = decode(encode(msg), message_type, "ptp/test")
    assert back == msg or _equal(back, msg)


def test_array_views_are_zero_copy_and_exact():
    a = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    arr = NDArray.from_numpy(a)
    np.testing.assert_array_equal(arr.to_numpy(), a)
    assert not arr.to_numpy().flags.writeable


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(dtype="float32", shape=(2, 2), data=b"\0" * 15),
        dict(dtype="complex64", shape=(1,), data=b"\0" * 8),
        dict(dtype="uint8", shape=(-1,), data=b""),
        dict(dtype="uint8", shape=(1, 1, 1, 1, 1), data=b"\0"),
    ],
)
def test_array_validation(kwargs):
    with pytest.raises(ValueError):
        NDArray(**kwargs)


def test_physical_ranges_are_enforced():
    good = sample(m.FootholdLabel)
    for field, value in (("friction", 1.2), ("friction", -0.1), ("stiffness", 0.5), ("stiffness", 11.0)):
        with pytest.raises(ValueError):
            m.FootholdLabel.model_validate({**good.model_dump(), field: value})


def test_error_names_key_field_and_reason():
    msg = sample(m.FootholdLabel)
    body = msgpack.packb(["FootholdLabel", {**msg.model_dump(), "friction": 7.0}], use_bin_type=True)
    attachment = b"PTP\x01" + len(body).to_bytes(4, "little") + body
    with pytest.raises(DecodeError) as info:
        decode(Frame(b"", attachment), m.FootholdLabel, "ptp/r/decoder/foothold/v1")
    assert info.value.key == "ptp/r/decoder/foothold/v1"
    assert info.value.field == "friction"
    assert "less than or equal" in info.value.reason


# --- fuzz: every failure is a DecodeError, nothing else escapes ---------------------------


def _frame(type_name, tree, tail=b"", payload=b""):
    body = msgpack.packb([type_name, tree], use_bin_type=True)
    return Frame(payload, b"PTP\x01" + len(body).to_bytes(4, "little") + body + tail)


def _mutations(msg: m.Message, rng: np.random.Generator):
    payload, good = encode(msg)
    name = type(msg).__name__
    body_len = int.from_bytes(good[4:8], "little")
    tree = msgpack.unpackb(good[8 : 8 + body_len], raw=False)[1]
    tail = good[8 + body_len :]
    yield Frame(payload, bytes(rng.integers(0, 256, int(rng.integers(0, 64)), dtype=np.uint8)))  # random bytes
    yield Frame(payload, good[: int(rng.integers(0, len(good)))])  # truncated attachment
    yield Frame(payload, good[:8] + bytes(rng.integers(0, 256, 16, dtype=np.uint8)) + good[24:])  # corrupt body
    if payload:
        yield Frame(payload[: len(payload) // 2], good)  # truncated array payload
        yield Frame(payload + b"\0", good)
    yield _frame("NotAType", tree, tail, payload)
    for field in tree:
        for bad in ("a string", 2**64 - 1, -5, [1, 2], {"x": 1}, None, 3.5e300, float("nan")):
            if tree[field] == bad:
                continue
            yield _frame(name, {**tree, field: bad}, tail, payload)
    yield _frame(name, {**tree, "unexpected": 1}, tail, payload)
    for field in list(tree):
        yield _frame(name, {k: v for k, v in tree.items() if k != field}, tail, payload)
    # wrong shapes: an array reference whose shape disagrees with its bytes
    for field, value in tree.items():
        if isinstance(value, dict) and "__nd__" in value:
            dtype, shape, off, size = value["__nd__"]
            yield _frame(name, {**tree, field: {"__nd__": [dtype, [*shape, 2], off, size]}}, tail, payload)
            yield _frame(name, {**tree, field: {"__nd__": [dtype, shape, off, size + 10**6]}}, tail, payload)
            yield _frame(name, {**tree, field: {"__nd__": "nonsense"}}, tail, payload)


@pytest.mark.parametrize("message_type", ALL, ids=lambda t: t.__name__)
def test_fuzz_decoding_rejects_with_one_error_type(message_type):
    rng = np.random.default_rng(7)
    msg = sample(message_type, 3)
    count = 0
    for payload in _mutations(msg, rng):
        try:
            decoded = decode(payload, message_type, "ptp/fuzz")
        except DecodeError:
            count += 1
            continue
        # A mutation may happen to be valid (e.g. a float field given -5): it must then be a
        # message of the right type that travels on unchanged.
        assert isinstance(decoded, message_type)
        assert _equal(decode(encode(decoded), message_type, "ptp/fuzz"), decoded)
    assert count > 10


@pytest.mark.parametrize("message_type", ALL, ids=lambda t: t.__name__)
@settings(max_examples=50, deadline=None)
@given(payload=st.binary(max_size=64), attachment=st.binary(max_size=256))
def test_fuzz_random_bytes(message_type, payload, attachment):
    with pytest.raises(DecodeError):
        decode(Frame(payload, attachment), message_type, "ptp/fuzz")


def test_largest_array_travels_uncopied():
    frame = sample(m.CameraFrame, 1, size=64)  # float32 depth is the largest array
    wire = encode(frame)
    assert wire.payload is frame.depth.data
    back = decode(wire, m.CameraFrame)
    assert back.depth.data is wire.payload
    np.testing.assert_array_equal(back.image.to_numpy(), frame.image.to_numpy())


def test_out_of_range_values_rejected_for_every_physical_field():
    for message_type in (m.GroundTruthFeet, m.DecoderEstimate, m.FootholdLabel):
        msg = sample(message_type)
        tree = msg.model_dump()
        for field in ("friction", "stiffness"):
            bad = [20.0] * 4 if isinstance(tree[field], list) else 20.0
            with pytest.raises(DecodeError):
                decode(_frame(message_type.__name__, {**tree, field: bad}), message_type)


def test_header_takes_this_builds_schema_version_only():
    header = m.Header(stamp_ns=0, seq=0, source="t")
    assert header.schema_version == m.SCHEMA_VERSION
    assert m.Header(schema_version=m.SCHEMA_VERSION, stamp_ns=0, seq=0, source="t") == header
    with pytest.raises(ValueError):
        m.Header(schema_version=m.SCHEMA_VERSION + 1, stamp_ns=0, seq=0, source="t")


def test_a_key_is_its_one_robot_pattern_and_both_validate_the_robot():
    from proto import keys
    from proto import topics as t

    for topic in t.ALL_TOPICS:
        assert (
            keys.key(topic, "r1")
            == keys.pattern(topic, "r1")
            == f"ptp/r1/{topic.service}/{topic.name}/v{m.SCHEMA_VERSION}"
        )
    for build in (keys.key, keys.pattern):
        with pytest.raises(keys.BadKey):
            build(t.FOOTHOLD, "r/1")
    good = keys.key(t.FOOTHOLD, "r1")
    # A chunk with a final newline, a version in non-ASCII digits: BadKey, as every bad key.
    for bad in (good.replace("r1", "r1\n"), good.replace(f"v{m.SCHEMA_VERSION}", "v\u00b2"), good + "x"):
        with pytest.raises(keys.BadKey):
            keys.topic_of(bad)


def test_liveliness_tokens_carry_the_schema_version():
    import zenoh

    from proto import keys

    token = keys.liveliness("r1", "decoder")
    assert token == f"ptp/alive/r1/decoder/v{m.SCHEMA_VERSION}" and keys.parse_liveliness(token) == ("r1", "decoder")
    pattern = zenoh.KeyExpr(keys.liveliness_pattern())
    assert pattern.intersects(zenoh.KeyExpr(token))
    other_version = f"ptp/alive/r1/decoder/v{m.SCHEMA_VERSION + 1}"
    assert not pattern.intersects(zenoh.KeyExpr(other_version))
    for bad in (other_version, "ptp/alive/r1/decoder"):
        with pytest.raises(keys.BadKey):
            keys.parse_liveliness(bad)


def test_header_rejects_unknown_fields_and_stamps_beyond_int64():
    with pytest.raises(ValueError):
        m.Header(stamp_ns=0, seq=0, source="t", colour="red")
    with pytest.raises(ValueError):
        m.Header(stamp_ns=m.INT64_MAX + 1, seq=0, source="t")
    assert m.Header(stamp_ns=m.INT64_MAX, seq=0, source="t").stamp_ns == m.INT64_MAX


def test_camera_models_that_cannot_project_are_rejected():
    good = sample(m.CameraFrame).camera.model_dump()
    rotated = np.eye(4)
    rotated[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    m.CameraModel(**{**good, "T_world_camera": rotated.ravel().tolist()})  # a rotation is fine
    sheared = np.eye(4)
    sheared[0, 1] = 0.5
    projective = np.eye(4)
    projective[3, 0] = 1.0
    mirrored = np.diag([1.0, 1.0, -1.0, 1.0])
    for bad in (
        {"fx": float("inf")},
        {"fy": 1e308},
        {"width": 4096, "height": 1},
        {"T_world_camera": sheared.ravel().tolist()},
        {"T_world_camera": projective.ravel().tolist()},
        {"T_world_camera": mirrored.ravel().tolist()},
    ):
        with pytest.raises(ValueError):
            m.CameraModel(**{**good, **bad})


def test_non_finite_features_and_error_statistics_are_rejected():
    features = sample(m.DenseFeatures)
    values = features.features.to_numpy().copy()
    values.flat[3] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        m.DenseFeatures(**{**dict(features), "features": NDArray.from_numpy(values)})
    no_channels = np.zeros((0, *values.shape[1:]), values.dtype)
    with pytest.raises(ValueError, match="C >= 1"):
        m.DenseFeatures(**{**dict(features), "features": NDArray.from_numpy(no_channels)})
    weights = sample(m.ModelWeights)
    for beyond in (float("inf"), 1e39):  # 1e39: finite as float64, inf in the float32 every consumer uses
        with pytest.raises(ValueError):
            m.ModelWeights(**{**dict(weights), "supervised_error_std": beyond})
    proprio = sample(m.Proprioception)
    with pytest.raises(ValueError, match="less than or equal to 34028234663852886"):
        m.Proprioception(**{**dict(proprio), "joint_velocity": [1e39] * m.NUM_JOINTS})


def test_prediction_maps_are_of_their_dtype_and_the_camera_size():
    good = sample(m.DensePrediction, size=6)
    for field in ("friction", "stiffness", "reconstruction_error", "confidence", "confidence_baseline"):
        a = getattr(good, field).to_numpy()
        other = np.float32 if a.dtype == np.uint8 else np.uint8
        with pytest.raises(ValueError, match="expected dtype"):
            m.DensePrediction(**{**dict(good), field: NDArray.from_numpy(a.astype(other))})
    camera = good.camera.model_copy(update={"width": 3, "height": 3})  # the maps are 6 x 6
    with pytest.raises(ValueError, match=r"must be \(camera.height, camera.width\)"):
        m.DensePrediction(**{**dict(good), "camera": camera})


COUNTERS = {
    m.Header: ("stamp_ns", "seq"),
    m.GroundTruthImage: ("frame_seq",),
    m.DenseFeatures: ("frame_seq",),
    m.DensePrediction: ("frame_seq", "model_version"),
    m.ModelWeights: ("run_id", "run_nonce", "version", "step"),
    m.TrainingStats: ("step", "model_version", "batch_pixels"),
    m.TrainingBatchRequest: ("seed",),
    m.TrainingBatch: ("node_count", "supervised_node_count"),
    m.GraphStats: ("node_count", "supervised_node_count", "foothold_count", "labelled_pixels"),
    m.ServiceStatus: ("received", "published", "rejected"),
}


@pytest.mark.parametrize("message_type", COUNTERS, ids=lambda t: t.__name__)
def test_counters_fit_int64(message_type):
    good = m.Header(stamp_ns=0, seq=0, source="t") if message_type is m.Header else sample(message_type)
    for field in COUNTERS[message_type]:
        assert message_type(**{**dict(good), field: m.INT64_MAX}) is not None
        with pytest.raises(ValueError, match="less than or equal to 9223372036854775807"):
            message_type(**{**dict(good), field: 2**63})


def test_the_pose_of_a_frame_is_documented_as_the_robots():
    for message_type in (m.CameraFrame, m.DenseFeatures):
        assert "robot base pose at capture" in message_type.model_fields["pose"].description


def test_bytes_in_the_json_form_are_standard_base64_as_foxglove_reads_them_and_either_alphabet_reads_back():
    raw = bytes([0xFB, 0xFF, 0xBF])  # "+/+/" in the standard alphabet, "-_-_" in the URL-safe one
    array = NDArray(dtype="uint8", shape=(3,), data=raw)
    weights = sample(m.ModelWeights).model_copy(update={"state": raw})
    assert json.loads(array.model_dump_json())["data"] == "+/+/"
    assert json.loads(weights.model_dump_json())["state"] == "+/+/"
    assert array.model_dump()["data"] == raw  # the msgpack body's form stays bytes
    for text in ("+/+/", "-_-_"):  # recordings made before this change wrote the URL-safe one
        assert NDArray.model_validate_json(json.dumps({"dtype": "uint8", "shape": [3], "data": text})).data == raw
    # The schemas say so, for every bytes field a tool outside Python meets.
    for message_type in ALL:
        text = json.dumps(message_type.model_json_schema())
        assert "base64url" not in text and '"format": "binary"' not in text  # a plain bytes field is neither
    assert NDArray.model_json_schema()["properties"]["data"]["contentEncoding"] == "base64"
    assert m.ModelWeights.model_json_schema()["properties"]["state"]["contentEncoding"] == "base64"


def test_no_robot_may_take_the_liveliness_chunk_for_its_name():
    """ptp/alive/decoder/foothold/v3 would read as robot decoder's foothold-service token."""
    from proto import keys
    from proto import topics as t
    from shared.settings import ServiceSettings

    for build in (lambda: keys.key(t.FOOTHOLD, "alive"), lambda: keys.liveliness("alive", "decoder")):
        with pytest.raises(keys.BadKey, match="'alive' is the liveliness keys' chunk"):
            build()
    with pytest.raises(keys.BadKey, match="'alive' is the liveliness keys' chunk"):
        keys.topic_of("ptp/alive/decoder/foothold/v3")  # before, robot alive's foothold
    with pytest.raises(ValueError, match="'alive' is the liveliness keys' chunk, not a robot name"):
        ServiceSettings(robot="alive")
