"""The Bus over a real Zenoh session."""

from __future__ import annotations

import logging
import threading

import zenoh

from proto.topics import QoS
from shared.bus import Bus, Closeable, QueryHandler, SampleCallback

log = logging.getLogger(__name__)

_PUBLISHER_QOS = {
    # Labels, weights, commands: never dropped; a slow reader pushes back on the writer.
    QoS.RELIABLE: dict(reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK),
    # Frames and feature maps: drop rather than queue behind a slow reader.
    QoS.LATEST: dict(
        reliability=zenoh.Reliability.BEST_EFFORT, congestion_control=zenoh.CongestionControl.DROP, express=True
    ),
}


class _Undeclare:
    def __init__(self, entity):
        self._entity = entity

    def close(self) -> None:
        if self._entity is not None:
            self._entity.undeclare()
            self._entity = None


class ZenohBus(Bus):
    def __init__(self, config: zenoh.Config):
        self._session = zenoh.open(config)
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._entities: list[_Undeclare] = []
        self._lock = threading.Lock()
        self._closed = False

    @property
    def session(self) -> zenoh.Session:
        return self._session

    def put(self, key: str, payload: bytes, qos: QoS) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            with self._lock:
                pub = self._publishers.get(key)
                if pub is None:
                    pub = self._session.declare_publisher(key, **_PUBLISHER_QOS[qos])
                    self._publishers[key] = pub
        pub.put(payload)

    def _track(self, entity) -> Closeable:
        handle = _Undeclare(entity)
        with self._lock:
            self._entities.append(handle)
        return handle

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Closeable:
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT and not self._closed:
                callback(str(sample.key_expr), sample.payload.to_bytes())

        return self._track(self._session.declare_subscriber(key_expr, on_sample))

    def serve(self, key_expr: str, handler: QueryHandler) -> Closeable:
        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            key = str(query.key_expr)

            def reply(data: bytes | None) -> None:
                try:
                    if data is not None:
                        query.reply(key, data)
                finally:
                    query.drop()  # sends the final reply so the querier stops waiting

            handler(key, payload, reply)

        return self._track(self._session.declare_queryable(key_expr, on_query, complete=True))

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[tuple[str, bytes]]:
        replies = []
        for reply in self._session.get(key, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                replies.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
            else:
                log.warning("query %s: error reply %s", key, reply.err.payload.to_string())
        return replies

    def declare_liveliness(self, key: str) -> Closeable:
        return self._track(self._session.liveliness().declare_token(key))

    def alive(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        tokens = self._session.liveliness().get(key_expr, timeout=timeout_s)
        return sorted(str(r.ok.key_expr) for r in tokens if r.ok is not None)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True  # callbacks stop delivering before we undeclare
        with self._lock:
            entities, self._entities = self._entities, []
            publishers, self._publishers = list(self._publishers.values()), {}
        for e in entities:
            e.close()
        for p in publishers:
            p.undeclare()
        self._session.close()
