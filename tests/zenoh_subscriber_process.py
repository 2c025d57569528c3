"""A subscriber in its own process, for the kill test: prints each received seq."""

import sys
import threading

from proto import keys
from proto import messages as m
from proto import topics as t
from shared.codec import decode
from shared.loopback_peers import peer

bus = peer(int(sys.argv[1]), [int(sys.argv[2])])


def on_sample(key: str, payload: bytes) -> None:
    print(decode(payload, m.FootholdLabel, key).header.seq, flush=True)


bus.subscribe(keys.pattern(t.FOOTHOLD), on_sample)
print("ready", flush=True)
threading.Event().wait()
