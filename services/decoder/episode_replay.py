"""Recorded episodes replayed as the live messages the simulator would have published."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import h5py

from proto.arrays import NDArray
from proto.messages import CONTROL_PERIOD_NS, Header, HeightSamples, Proprioception

PROPRIOCEPTION_FIELDS = [n for n in Proprioception.model_fields if n != "header"]


def episode_messages(
    path: Path, start: int = 0, stop: int | None = None, source: str = "simulator"
) -> Iterator[tuple[Proprioception, HeightSamples]]:
    """One (Proprioception, HeightSamples) pair per recorded control step, stamped t * dt."""
    with h5py.File(path, "r") as f:
        dt_ns = round(float(f.attrs["dt"]) * 1e9) if "dt" in f.attrs else CONTROL_PERIOD_NS
        arrays = {n: f[n][()] for n in (*PROPRIOCEPTION_FIELDS, "heights")}
        pattern = NDArray.from_numpy(f["pattern_xy"][()])
    stop = arrays["command"].shape[0] if stop is None else stop
    for t in range(start, stop):
        header = Header(stamp_ns=t * dt_ns, seq=t, source=source)
        values = {n: arrays[n][t].tolist() for n in PROPRIOCEPTION_FIELDS}
        values["foot_contact"] = [bool(c) for c in arrays["foot_contact"][t]]
        values["segment_start"] = bool(arrays["segment_start"][t])
        yield (
            Proprioception(header=header, **values),
            HeightSamples(header=header, heights=NDArray.from_numpy(arrays["heights"][t]), pattern_xy=pattern),
        )
