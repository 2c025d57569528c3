"""The one table of every ptp service: module, keys read and written, queries, rate.

The launcher, docker-compose.yml and the tests are derived from or checked against it.
"""

from __future__ import annotations

from dataclasses import dataclass

from proto import topics as t
from proto.topics import Topic

# A service's exit status when its settings or files cannot work: the launcher does not restart it.
EXIT_CANNOT_START = 2


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    module: str  # `python -m <module>` runs it alone; <module>.service holds Settings and build_core
    reads: tuple[Topic, ...]
    writes: tuple[Topic, ...]
    rate_hz: float  # the rate it must keep in real time
    # The output it publishes at rate_hz (what its rate is judged by); None: it follows its inputs.
    rate_topic: Topic | None = None
    ticks: bool = False  # the runner calls core.tick() at rate_hz (sources and loops)
    serves: tuple[Topic, ...] = ()  # queryables it answers
    queries: tuple[Topic, ...] = ()  # queryables it asks
    port: int = 0  # loopback listen port in peer mode
    # Hears every robot's keys (it keeps per-robot state); otherwise only settings.robot's.
    multi_robot: bool = False
    # Keeps state under var/<name> that must outlive its process (a store, checkpoints).
    persistent: bool = False
    # Before it runs, it waits (up to settings.wait_for_s) for the liveliness of the services
    # downstream of it (downstream_of): the simulator's mission starts once the services that hear
    # it are up, not while they load their models, so what a mission's first seconds teach does
    # not depend on start-up order.
    waits_for_downstream: bool = False

    @property
    def status_topic(self) -> Topic:
        return t.status_topic(self.name)

    def refuse_unused_settings(self, settings) -> None:
        """Every service takes tick_hz and wait_for_s (ServiceSettings), but only a ticking one
        honours the first and only one that waits the second: set elsewhere, either would be
        ignored without a word, as a misspelled variable would."""
        unused = []
        if not self.ticks and settings.tick_hz is not None:
            unused.append("tick_hz (it does not tick: it follows its inputs)")
        if not self.waits_for_downstream and "wait_for_s" in settings.model_fields_set:
            unused.append("wait_for_s (it waits for no other service)")
        if unused:
            raise ValueError(f"{self.name} has no use for {' or '.join(unused)}")


SERVICES: tuple[ServiceSpec, ...] = (
    ServiceSpec(
        name="simulator",
        module="services.simulator",
        reads=(t.COMMAND, t.COMMAND_RELEASE),
        writes=(t.PROPRIOCEPTION, t.HEIGHT_SAMPLES, t.POSE, t.CAMERA, t.GT_FEET, t.GT_IMAGE),
        rate_hz=50.0,
        rate_topic=t.PROPRIOCEPTION,
        ticks=True,
        port=7451,
        waits_for_downstream=True,
    ),
    ServiceSpec(
        name="decoder",
        module="services.decoder",
        reads=(t.PROPRIOCEPTION, t.HEIGHT_SAMPLES),
        writes=(t.DECODER_ESTIMATE, t.FOOTHOLD),
        rate_hz=50.0,
        rate_topic=t.DECODER_ESTIMATE,
        port=7452,
        multi_robot=True,
    ),
    ServiceSpec(
        name="inference",
        module="services.inference",
        reads=(t.CAMERA, t.WEIGHTS),
        writes=(t.DENSE_FEATURES, t.DENSE_PREDICTION),
        rate_hz=5.0,
        rate_topic=t.DENSE_PREDICTION,
        port=7453,
    ),
    ServiceSpec(
        name="self_supervision",
        module="services.self_supervision",
        reads=(t.DENSE_FEATURES, t.FOOTHOLD),
        writes=(t.GRAPH_STATS,),
        serves=(t.TRAINING_BATCH,),
        rate_hz=5.0,
        port=7454,
        persistent=True,
    ),
    ServiceSpec(
        name="trainer",
        module="services.trainer",
        reads=(),
        writes=(t.WEIGHTS, t.TRAINING_STATS),
        queries=(t.TRAINING_BATCH,),
        # The paper's loop ran at about 2 Hz on its GPU; this one reaches 9-14 Hz on two CPU cores
        # (make bench) and is held at 4 beside the other services.
        rate_hz=4.0,
        rate_topic=t.TRAINING_STATS,
        ticks=True,
        port=7455,
        persistent=True,
    ),
)

# Producers outside the service table: a person or their tool (`ptp command`).
EXTERNAL_PRODUCERS = ("operator",)

BY_NAME = {s.name: s for s in SERVICES}


def unknown_services(names) -> str | None:
    """What is wrong with `names` as service names (None if nothing), for an error message."""
    unknown = sorted(set(names) - set(BY_NAME))
    return f"no such service: {', '.join(unknown)}; services are: {', '.join(BY_NAME)}" if unknown else None


def downstream_of(name: str) -> tuple[str, ...]:
    """The services that read what it or a service downstream of it writes, or query what one
    serves, in table order."""
    downstream: set[str] = set()
    grew = True
    while grew:
        heard = {topic for s in SERVICES if s.name == name or s.name in downstream for topic in (*s.writes, *s.serves)}
        new = {s.name for s in SERVICES if s.name != name and set((*s.reads, *s.queries)) & heard} - downstream
        downstream |= new
        grew = bool(new)
    return tuple(s.name for s in SERVICES if s.name in downstream)


def spec(name: str) -> ServiceSpec:
    try:
        return BY_NAME[name]
    except KeyError:
        raise SystemExit(unknown_services([name])) from None
