"""ptp bus vs raw Zenoh, two processes on loopback: throughput, p50 round trip, and the ratio."""

from __future__ import annotations

import math
import queue
import statistics
import subprocess
import sys
import time

import numpy as np
import zenoh

from proto import messages as m
from proto.arrays import NDArray
from proto.topics import QoS
from shared.codec import Frame, decode, encode
from shared.loopback_peers import free_port, peer, service_process
from shared.zenoh_bus import ZenohBus

# Frame sizes on the wire; the smallest is a 1-pixel image, the message's own fields alone.
SIZES = {"0.5 KB": 0, "100 KB": 100_000, "1 MB": 1_000_000, "3 MB": 3_000_000}
# Bursts of about half a second or more: a shorter one is at the mercy of one scheduler hiccup.
BURST = {"0.5 KB": 8000, "100 KB": 4000, "1 MB": 3000, "3 MB": 1000}
ROUNDS = 7
PINGS = {"0.5 KB": 300, "100 KB": 200, "1 MB": 100, "3 MB": 50}
BODY_BYTES = 460  # about what a CameraFrame's fields take beside its image


def _frame(nbytes: int) -> m.CameraFrame:
    side = max(1, int(math.sqrt(max(nbytes - BODY_BYTES, 3) / 3)))
    img = np.random.default_rng(0).integers(0, 256, (side, side, 3), dtype=np.uint8)
    cam = m.CameraModel(
        width=side, height=side, fx=100, fy=100, cx=side / 2, cy=side / 2, T_world_camera=list(np.eye(4).ravel())
    )
    pose = m.Pose(position=[0, 0, 0], orientation_xyzw=[0, 0, 0, 1])
    return m.CameraFrame(
        header=m.Header(stamp_ns=0, seq=0, source="bench"), image=NDArray.from_numpy(img), camera=cam, pose=pose
    )


class _Side:
    """One mode's sender: raw puts bytes on a publisher; ptp encodes a message through ZenohBus."""

    def __init__(self, bus: ZenohBus, mode: str):
        self.mode, self.bus = mode, bus
        s = bus.session
        self.replies: queue.Queue = queue.Queue()
        self.done: queue.Queue = queue.Queue()
        qos = dict(reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK)
        self.raw_pubs = {k: s.declare_publisher(f"bench/raw/{k}", **qos) for k in ("ping", "burst")}
        self.subs = [
            s.declare_subscriber(
                f"bench/{mode}/pong",
                lambda x: self.replies.put(
                    Frame(x.payload.to_bytes(), x.attachment.to_bytes() if x.attachment is not None else b"")
                ),
            ),
            s.declare_subscriber(f"bench/{mode}/done", lambda x: self.done.put(int(x.payload.to_bytes()))),
        ]

    def send(self, kind: str, msg: m.CameraFrame, raw: bytes) -> None:
        if self.mode == "raw":
            self.raw_pubs[kind].put(raw)
        else:
            self.bus.put(f"bench/ptp/{kind}", encode(msg), QoS.RELIABLE)

    def receive(self) -> None:
        data = self.replies.get(timeout=10)
        if self.mode == "ptp":
            decode(data, m.CameraFrame, "bench/ptp/pong")

    def end_burst(self) -> int:
        if self.mode == "raw":
            self.raw_pubs["burst"].put(b"END")
        else:
            self.bus.put("bench/ptp/burst", Frame(b"END", b""), QoS.RELIABLE)
        return self.done.get(timeout=60)


def wire_bytes(msg: m.CameraFrame) -> int:
    payload, attachment = encode(msg)
    return len(payload) + len(attachment)


def _measure(side: _Side, label: str) -> tuple[float, float]:
    msg = _frame(SIZES[label])
    # Raw sends as many bytes as ptp's frame holds; ptp encodes the whole message every time
    # (the image rides uncopied beside the msgpack body) and the peer decodes and validates it.
    raw = msg.image.data + bytes(wire_bytes(msg) - len(msg.image.data))
    for _ in range(5):
        side.send("ping", msg, raw)
        side.receive()
    rtts = []
    for _ in range(PINGS[label]):
        t0 = time.perf_counter()
        side.send("ping", msg, raw)
        side.receive()
        rtts.append(time.perf_counter() - t0)
    n = BURST[label]
    t0 = time.perf_counter()
    for _ in range(n):
        side.send("burst", msg, raw)
    got = side.end_burst()
    elapsed = time.perf_counter() - t0
    if got != n:
        raise RuntimeError(f"{side.mode} {label}: peer counted {got} of {n}")
    return n / elapsed, statistics.median(rtts)


def run() -> list[tuple[str, str, str]]:
    pa, pb = free_port(), free_port()
    bus = peer(pa, [pb])
    far = service_process(
        "bench.transport_peer", [], pb, [pa], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    rows = []
    try:
        assert far.stdout.readline().strip() == "ready"
        time.sleep(1.0)
        sides = {mode: _Side(bus, mode) for mode in ("raw", "ptp")}
        print(f"{'payload':>8} {'mode':>4} {'msg/s':>9} {'MB/s':>8} {'p50 RTT ms':>11}", file=sys.stderr)
        for label, size in SIZES.items():
            nbytes = wire_bytes(_frame(size))
            # Rounds interleave raw and ptp, so each round's ratio compares neighbours in time, and
            # alternate which goes first, so neither always runs in the other's wake; timings here
            # swing 2x from run to run, so the median ratio is what is reported.
            rounds = {"raw": [], "ptp": []}
            for i in range(ROUNDS):
                for mode in ("raw", "ptp") if i % 2 == 0 else ("ptp", "raw"):
                    rounds[mode].append(_measure(sides[mode], label))
            ratios = sorted(p[0] / r[0] for p, r in zip(rounds["ptp"], rounds["raw"], strict=True))
            best = {mode: (max(x[0] for x in v), min(x[1] for x in v)) for mode, v in rounds.items()}
            for mode in ("raw", "ptp"):
                rate, rtt = best[mode]
                print(
                    f"{label:>8} {mode:>4} {rate:>9.0f} {rate * nbytes / 1e6:>8.1f} {rtt * 1e3:>11.3f}", file=sys.stderr
                )
            target = ">= 0.8x raw" if size >= 1_000_000 else "(report)"
            rows.append(
                (
                    f"transport {label}: ptp/raw throughput (median of {ROUNDS} paired rounds)",
                    target,
                    f"{statistics.median(ratios):.2f}x (rounds {ratios[0]:.2f}-{ratios[-1]:.2f}; best "
                    f"{best['ptp'][0]:.0f} vs {best['raw'][0]:.0f} msg/s, {best['ptp'][0] * nbytes / 1e6:.0f} vs "
                    f"{best['raw'][0] * nbytes / 1e6:.0f} MB/s)",
                )
            )
            rows.append(
                (
                    f"transport {label}: p50 RTT ptp / raw",
                    "(report)",
                    f"{best['ptp'][1] * 1e3:.3f} / {best['raw'][1] * 1e3:.3f} ms",
                )
            )
    finally:
        far.stdin.close()
        far.wait(10)
        bus.close()
    return rows


if __name__ == "__main__":
    for row in run():
        print(" | ".join(row))
