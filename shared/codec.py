"""Message <-> bytes. msgpack for the structure; array bytes framed after it, uncopied by msgpack.

Frame: ``b"PTP" + version byte | u32 body length | msgpack body | array buffers...``.
The body holds ``[type name, tree]`` where each NDArray is ``{"__nd__": [dtype, shape, offset, size]}``
pointing into the buffer section. Carrying big arrays outside msgpack was measured at about
0.8x raw Zenoh throughput at 1 MB, against 0.5x for msgpack of a whole ``model_dump()``.
"""

from __future__ import annotations

import struct
from typing import Any, TypeVar

import msgpack
from pydantic import BaseModel, ValidationError

from proto.arrays import NDArray
from proto.messages import Message

MAGIC = b"PTP\x01"
_PREFIX = struct.Struct("<4sI")
_ND = "__nd__"
M = TypeVar("M", bound=Message)


class DecodeError(ValueError):
    """The one error a bad payload raises: which key, which field, why."""

    def __init__(self, key: str, field: str, reason: str):
        self.key, self.field, self.reason = key, field, reason
        super().__init__(f"{key or '<no key>'}: field {field or '<payload>'}: {reason}")


def _tree(value: Any, buffers: list[bytes], offset: list[int]) -> Any:
    if isinstance(value, NDArray):
        size = len(value.data)
        ref = {_ND: [value.dtype, list(value.shape), offset[0], size]}
        buffers.append(value.data)
        offset[0] += size
        return ref
    if isinstance(value, BaseModel):
        return {name: _tree(getattr(value, name), buffers, offset) for name in type(value).model_fields}
    if isinstance(value, (list, tuple)):
        return [_tree(v, buffers, offset) for v in value]
    if isinstance(value, dict):
        return {k: _tree(v, buffers, offset) for k, v in value.items()}
    return value


def encode(message: Message) -> bytes:
    buffers: list[bytes] = []
    tree = _tree(message, buffers, [0])
    body = msgpack.packb([type(message).__name__, tree], use_bin_type=True)
    return b"".join([_PREFIX.pack(MAGIC, len(body)), body, *buffers])


def decode(payload: bytes | bytearray | memoryview, message_type: type[M], key: str = "") -> M:
    view = memoryview(payload)
    if len(view) < _PREFIX.size:
        raise DecodeError(key, "", f"payload of {len(view)} bytes is shorter than the frame prefix")
    magic, body_len = _PREFIX.unpack_from(view)
    if magic != MAGIC:
        raise DecodeError(key, "", f"bad frame magic {bytes(magic)!r}")
    start = _PREFIX.size
    if start + body_len > len(view):
        raise DecodeError(key, "", f"body length {body_len} runs past the {len(view)}-byte payload")
    buffers = view[start + body_len :]

    def hook(obj: dict) -> Any:
        ref = obj.get(_ND)
        if ref is None:
            return obj
        if not (isinstance(ref, list) and len(ref) == 4 and isinstance(ref[2], int) and isinstance(ref[3], int)):
            raise DecodeError(key, _ND, "malformed array reference")
        dtype, shape, off, size = ref
        if off < 0 or size < 0 or off + size > len(buffers):
            raise DecodeError(key, _ND, f"array bytes [{off}, {off + size}) outside the {len(buffers)}-byte buffer")
        return {"dtype": dtype, "shape": shape, "data": bytes(buffers[off : off + size])}

    try:
        unpacked = msgpack.unpackb(view[start : start + body_len], object_hook=hook, raw=False, strict_map_key=False)
    except DecodeError:
        raise
    except Exception as exc:  # msgpack raises a zoo of types for corrupt input
        raise DecodeError(key, "", f"msgpack: {type(exc).__name__}: {exc}") from None
    if not (isinstance(unpacked, list) and len(unpacked) == 2 and isinstance(unpacked[1], dict)):
        raise DecodeError(key, "", "body is not [type, fields]")
    type_name, tree = unpacked
    if type_name != message_type.__name__:
        raise DecodeError(key, "__type__", f"carries {type_name!r}, expected {message_type.__name__}")
    try:
        return message_type.model_validate(tree)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"])
        raise DecodeError(key, field, f"{first['msg']} ({exc.error_count()} error(s))") from None
    except (TypeError, ValueError) as exc:
        raise DecodeError(key, "", f"{type(exc).__name__}: {exc}") from None
