"""Process replay (as openpilot's): a recorded input stream through one service core, outputs kept.

`python -m evaluation.process_replay record` simulates a short mission with the simulator core
and records what the decoder reads (tests/data/replay/decoder_input.mcap), then replays it
through the decoder core and records the reference outputs (decoder_reference.mcap). The test
replays the input again and compares with the reference within a tolerance, so a change in the
decoder's behaviour shows up as a failing test, not as a silent drift.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from proto import keys
from shared.bus import InMemoryBus
from shared.codec import encode
from shared.mcap_recording import McapRecorder, read_recording
from shared.service_main import load_service
from shared.service_runner import ServiceRunner
from shared.service_table import spec

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "data" / "replay"


def replay_through(service: str, recording: Path, settings_overrides: dict | None = None) -> list:
    """Feed a recording to one service core on the in-memory bus; the (key, message) it publishes."""
    s, module = load_service(service)
    settings = module.Settings(**(settings_overrides or {}))
    bus = InMemoryBus()
    runner = ServiceRunner(module.build_core(settings), s, bus, settings)
    runner.start()
    outputs = []
    written = {keys.key(t, settings.robot) for t in s.writes}
    sub = bus.subscribe(keys.everything(), lambda k, f: outputs.append(k) if k in written else None)
    for _log_time, key, message in read_recording(recording):
        _robot, topic = keys.topic_of(key)
        if topic in s.reads:
            bus.put(key, encode(message), topic.qos)
            runner.process_pending()
    sub.close()
    runner.close()
    published = [(k, f) for k, f in bus.published if k in written]
    assert len(published) == len(outputs)
    return published


def record_inputs(path: Path, seconds: float, seed: int) -> None:
    """What the decoder reads, from the simulator core running a short outdoor mission."""
    from services.simulator.service import Settings, build_core

    settings = Settings(scenario="outdoor", seed=seed, camera=False)
    sim_spec = spec("simulator")
    bus = InMemoryBus()
    runner = ServiceRunner(build_core(settings), sim_spec, bus, settings)
    runner.start()
    recorder = McapRecorder(bus, path, [keys.pattern(t) for t in spec("decoder").reads])
    runner.run_ticks(round(seconds * sim_spec.rate_hz))
    recorder.close()
    runner.close()


def record_reference(inputs: Path, out: Path) -> None:
    bus = InMemoryBus()
    recorder = McapRecorder(bus, out)
    for key, frame in replay_through("decoder", inputs):
        bus.put(key, frame, keys.topic_of(key)[1].qos)
    recorder.close()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("action", choices=["record"])
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--seed", type=int, default=11)
    args = parser.parse_args(argv)
    FIXTURES.mkdir(parents=True, exist_ok=True)
    record_inputs(FIXTURES / "decoder_input.mcap", args.seconds, args.seed)
    record_reference(FIXTURES / "decoder_input.mcap", FIXTURES / "decoder_reference.mcap")
    print(f"wrote {FIXTURES}")


if __name__ == "__main__":
    main()
