"""The one typed-array model every image, map, mask and sample buffer travels in."""

from __future__ import annotations

import base64
import math
from typing import Annotated, Literal, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PlainSerializer, WithJsonSchema, model_validator

DType = Literal["uint8", "uint16", "int16", "int32", "int64", "float16", "float32", "float64", "bool"]
_ITEMSIZE = {name: np.dtype(name).itemsize for name in get_args(DType)}  # looked up on every array decoded

# Bytes in a message's JSON form (MCAP recordings) are standard base64 (RFC 4648 section 4), as
# Foxglove's JSON encoding reads bytes fields; pydantic's own "base64" writes the URL-safe alphabet.
# Reading takes either (val_json_bytes="base64"), so recordings made with the URL-safe one still read.
JsonBytes = Annotated[
    bytes,
    PlainSerializer(lambda b: base64.b64encode(b).decode("ascii"), return_type=str, when_used="json"),
    WithJsonSchema({"type": "string", "contentEncoding": "base64"}),
]
JSON_BYTES = dict(val_json_bytes="base64")  # the models' config for reading JsonBytes from JSON

# Bounds keep a malformed or hostile payload from allocating unbounded memory.
MAX_ARRAY_BYTES = 64 * 1024 * 1024
MAX_NDIM = 4
MAX_DIM = 1 << 20


class NDArray(BaseModel):
    """A dense row-major array: dtype from an allowed list, shape, raw little-endian bytes.

    On the wire the bytes travel outside the msgpack body (see shared.codec), so an image
    costs one copy, not a msgpack round trip.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", **JSON_BYTES)

    dtype: DType
    shape: tuple[int, ...] = Field(max_length=MAX_NDIM)
    data: JsonBytes = Field(repr=False, max_length=MAX_ARRAY_BYTES)

    @model_validator(mode="after")
    def _bytes_match_shape(self) -> NDArray:
        for d in self.shape:
            if d < 0 or d > MAX_DIM:
                raise ValueError(f"dimension {d} outside [0, {MAX_DIM}]")
        expected = math.prod(self.shape) * _ITEMSIZE[self.dtype]
        if expected != len(self.data):
            raise ValueError(f"data has {len(self.data)} bytes but shape {self.shape} x {self.dtype} needs {expected}")
        return self

    @classmethod
    def from_numpy(cls, array: np.ndarray) -> NDArray:
        a = np.ascontiguousarray(array)
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        return cls(dtype=str(a.dtype), shape=tuple(int(d) for d in a.shape), data=a.tobytes())

    def to_numpy(self) -> np.ndarray:
        """A read-only view on the payload bytes (no copy)."""
        return np.frombuffer(self.data, dtype=self.dtype).reshape(self.shape)

    def expect(
        self,
        *,
        ndim: int | None = None,
        dtypes: tuple[str, ...] | None = None,
        finite: bool = False,
        no_inf: bool = False,
    ) -> NDArray:
        """Check the array's rank, dtype and, with ``finite``, that it holds no NaN or inf (with
        ``no_inf``, no inf: NaN may mark a missing value); raises ValueError for the model validator
        calling it."""
        if ndim is not None and len(self.shape) != ndim:
            raise ValueError(f"expected a {ndim}-d array, got shape {self.shape}")
        if dtypes is not None and self.dtype not in dtypes:
            raise ValueError(f"expected dtype in {dtypes}, got {self.dtype}")
        if finite and not np.isfinite(self.to_numpy()).all():
            raise ValueError("the array holds NaN or inf")
        if no_inf and np.isinf(self.to_numpy()).any():
            raise ValueError("the array holds inf")
        return self
