"""The far end of the transport benchmark, in its own process: echoes pings, counts bursts.

Started by shared.loopback_peers.service_process: a loopback peer on the endpoints that puts in
PTP_ZENOH_LISTEN / PTP_ZENOH_CONNECT. Raw keys move bytes untouched; ptp keys decode the full
message (validation included) and re-encode it, as a service would. The END marker of a burst
is a bare payload.
"""

from __future__ import annotations

import sys

import zenoh

from proto.messages import CameraFrame
from shared.codec import Frame, decode, encode
from shared.zenoh_config import build_config

END = b"END"


def _frame_of(sample, payload: bytes) -> Frame:
    return Frame(payload, sample.attachment.to_bytes())


def main() -> None:
    session = zenoh.open(build_config())
    qos = dict(reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK)
    pubs = {k: session.declare_publisher(f"bench/{k}", **qos) for k in ("raw/pong", "ptp/pong", "raw/done", "ptp/done")}
    counts = {"raw": 0, "ptp": 0}

    def ping(mode):
        def on(sample):
            data = sample.payload.to_bytes()
            if mode == "raw":
                pubs["raw/pong"].put(data)
                return
            frame = encode(decode(_frame_of(sample, data), CameraFrame, "bench/ptp/ping"))
            pubs["ptp/pong"].put(frame.payload, attachment=frame.attachment)

        return on

    def burst(mode):
        def on(sample):
            data = sample.payload.to_bytes()
            if data == END:
                pubs[f"{mode}/done"].put(str(counts[mode]).encode())
                counts[mode] = 0
                return
            if mode == "ptp":
                decode(_frame_of(sample, data), CameraFrame, "bench/ptp/burst")
            counts[mode] += 1

        return on

    subs = [session.declare_subscriber(f"bench/{m}/ping", ping(m)) for m in ("raw", "ptp")]
    subs += [session.declare_subscriber(f"bench/{m}/burst", burst(m)) for m in ("raw", "ptp")]
    print("ready", flush=True)
    sys.stdin.read()  # runs until the benchmark closes our stdin
    for s in subs:
        s.undeclare()
    session.close()


if __name__ == "__main__":
    main()
