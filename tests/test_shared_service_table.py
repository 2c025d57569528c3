"""The service table is the one truth: launcher, compose, modules and topics agree with it."""

from __future__ import annotations

import importlib
import json
import os
import sys
from pathlib import Path

import pytest
import yaml

from proto import keys
from proto.export_schema import SCHEMA_DIR, rendered
from proto.topics import ALL_TOPICS, status_topic
from shared import compose_file
from shared import launcher as launcher_module
from shared.launcher import Launcher, service_command
from shared.service_core import ServiceCore
from shared.service_table import EXTERNAL_PRODUCERS, SERVICES, downstream_of
from shared.settings import ServiceSettings

ROOT = Path(__file__).resolve().parents[1]


def test_names_ports_and_modules_are_unique():
    for attr in ("name", "module", "port"):
        values = [getattr(s, attr) for s in SERVICES]
        assert len(values) == len(set(values)), attr
    assert {s.name for s in SERVICES} == {"simulator", "decoder", "inference", "self_supervision", "trainer"}


def test_every_topic_read_or_queried_has_a_producer_and_writes_are_owned():
    producers = {s.name for s in SERVICES} | set(EXTERNAL_PRODUCERS)
    written = {(t.service, t.name) for s in SERVICES for t in (*s.writes, *s.serves)}
    for s in SERVICES:
        for topic in (*s.reads, *s.queries):
            assert topic.service in producers, (s.name, topic.name)
            if topic.service not in EXTERNAL_PRODUCERS:
                assert (topic.service, topic.name) in written, (s.name, topic.name)
        for topic in (*s.writes, *s.serves):
            assert topic.service == s.name, f"{s.name} writes {topic.service}/{topic.name}"
    for s in SERVICES:
        for topic in s.serves:
            assert topic.request is not None
        for topic in s.queries:
            assert topic.request is not None


def test_every_topic_is_in_the_table_and_keys_round_trip():
    listed = {(t.service, t.name) for s in SERVICES for t in (*s.reads, *s.writes, *s.serves)}
    for topic in ALL_TOPICS:
        if not topic.ground_truth:  # ground truth is read by evaluation tools only
            assert (topic.service, topic.name) in listed, topic.name
        robot, back = keys.topic_of(keys.key(topic, "robot7"))
        assert (robot, back) == ("robot7", topic)


def test_every_service_module_has_settings_core_and_main():
    for s in SERVICES:
        module = importlib.import_module(f"{s.module}.service")
        assert issubclass(module.Settings, ServiceSettings)
        assert callable(module.build_core)
        main = (ROOT / s.module.replace(".", "/") / "__main__.py").read_text()
        assert f'main("{s.name}")' in main
        core_classes = [
            v
            for v in vars(importlib.import_module(f"{s.module}.service")).values()
            if isinstance(v, type) and issubclass(v, ServiceCore) and v is not ServiceCore
        ]
        assert any(c.name == s.name for c in core_classes), s.name


def test_launcher_runs_the_table_command_for_each_service(monkeypatch, tmp_path):
    started = []

    class Started:
        pid = 1

        def __init__(self, cmd, **kwargs):
            started.append((cmd, kwargs))

    monkeypatch.setattr(launcher_module.subprocess, "Popen", Started)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(launcher_module, "refuse_taken_ports", lambda specs, env: None)  # a stack may run here
    for p in Launcher().processes:
        p.start()
    assert [cmd for cmd, _ in started] == [[sys.executable, "-m", s.module] for s in SERVICES]
    for _, kwargs in started:
        # Where `ptp up` runs, with the repo importable and the launcher's pid to stop with.
        assert kwargs.get("cwd") in (None, str(tmp_path))
        assert kwargs["env"]["PYTHONPATH"] == str(ROOT) and kwargs["env"]["PTP_LAUNCHER_PID"] == str(os.getpid())
        assert kwargs["env"]["PYTHONSAFEPATH"] == "1"  # that directory's own packages shadow none of the repo's


def test_a_setting_the_service_does_not_honour_is_refused():
    for s in SERVICES:
        settings = importlib.import_module(f"{s.module}.service").Settings
        s.refuse_unused_settings(settings())
        for field, honoured in (("tick_hz", s.ticks), ("wait_for_s", s.waits_for_downstream)):
            if honoured:
                s.refuse_unused_settings(settings(**{field: 5.0}))
            else:
                with pytest.raises(ValueError, match=field):
                    s.refuse_unused_settings(settings(**{field: 5.0}))


def test_compose_file_is_generated_from_the_table_and_current():
    on_disk = (ROOT / "docker-compose.yml").read_text()
    assert on_disk == compose_file.render(), "docker-compose.yml is stale: run `make compose`"
    doc = yaml.safe_load(on_disk)
    services = doc["services"]
    assert set(services) == {s.name for s in SERVICES} | {compose_file.ROUTER}
    router = services[compose_file.ROUTER]
    assert "--no-multicast-scouting" in router["command"]
    assert router["ports"] == [f"127.0.0.1:{compose_file.ROUTER_PORT}:{compose_file.ROUTER_PORT}"]  # no other host
    # The router speaks the protocol of the zenoh the services pin.
    pinned = next(
        line for line in (ROOT / "requirements.txt").read_text().splitlines() if line.startswith("eclipse-zenoh==")
    )
    assert router["image"] == f"eclipse/zenoh:{pinned.split('==')[1]}"
    for s in SERVICES:
        entry = services[s.name]
        assert entry["command"] == service_command(s)
        assert entry["environment"]["PTP_ZENOH_MODE"] == "client"
        assert entry["environment"]["PTP_ZENOH_CONNECT"] == f"tcp/{compose_file.ROUTER}:{compose_file.ROUTER_PORT}"
        assert entry["healthcheck"]["test"][-1] == s.name


def test_no_two_compose_builds_export_one_tag():
    # Parallel builds of one new tag fail on a fresh machine (buildx bake: "already exists").
    built = [e["image"] for e in compose_file.compose()["services"].values() if "build" in e]
    assert len(built) == len(SERVICES) and len(set(built)) == len(built)


def test_constraints_agree_with_the_pinned_requirements():
    # A pin changed in requirements without `make constraints` would make the install fail.
    from packaging.utils import canonicalize_name

    def pins(name):
        lines = (ROOT / name).read_text().splitlines()
        pairs = (line.split("==") for line in lines if "==" in line and not line.startswith("#"))
        return {canonicalize_name(k): v for k, v in pairs}

    constraints = pins("constraints.txt")
    required = pins("requirements.txt") | pins("requirements-dev.txt")
    assert "torch" not in constraints
    assert {k: v for k, v in required.items() if k != "torch"}.items() <= constraints.items()


def test_the_image_creates_every_compose_mount_point_before_handing_var_to_its_user():
    # A named volume mounted where the image has no directory is created root-owned, and the
    # unprivileged user of the image could not write its store or checkpoints there.
    dockerfile = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    run = next(line for line in dockerfile.splitlines() if "mkdir -p" in line)
    made = {f"/app/{d}" for d in run.split("mkdir -p", 1)[1].split("&&")[0].split()}
    mounts = {v.split(":", 1)[1] for e in compose_file.compose()["services"].values() for v in e.get("volumes", ())}
    assert mounts == {f"/app/var/{s.name}" for s in SERVICES if s.persistent}
    assert mounts <= made and "/app/var/numba" in made  # NUMBA_CACHE_DIR
    assert run.index("mkdir -p") < run.index("chown -R ptp /app/var")
    assert dockerfile.index(run) < dockerfile.index("USER ptp")


def test_the_image_compiles_the_decoder_kernels_before_handing_var_to_its_user():
    # Compiled as root into NUMBA_CACHE_DIR: the chown after it lets the ptp user read them, and
    # write new ones where the CPU differs from the build machine's.
    import ast

    dockerfile = (ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    compile_run = next(line for line in dockerfile.splitlines() if "build_core" in line)
    code = compile_run.split('python -c "', 1)[1].rsplit('"', 1)[0]
    calls = {node.func.id for node in ast.walk(ast.parse(code)) if isinstance(node, ast.Call)}
    assert calls == {"Settings", "build_core"} and "from services.decoder.service import" in code
    assert "NUMBA_CACHE_DIR=/app/var/numba" in dockerfile
    assert dockerfile.index("COPY models") < dockerfile.index(compile_run) < dockerfile.index("chown -R ptp /app/var")


def test_services_marked_persistent_are_those_whose_state_defaults_to_var():
    from pathlib import Path

    from shared.service_main import load_service

    for s in SERVICES:
        settings = load_service(s.name)[1].Settings()
        paths = [v for v in settings.model_dump().values() if isinstance(v, Path) and v.parts[:1] == ("var",)]
        assert bool(paths) == s.persistent, s.name
        assert all(p.parts[1] == s.name for p in paths), f"{s.name}: state outside var/{s.name}: {paths}"


def test_a_rated_output_is_one_the_service_writes():
    for s in SERVICES:
        assert s.rate_topic is None or s.rate_topic in s.writes, s.name
    assert [s.name for s in SERVICES if s.rate_topic is None] == ["self_supervision"]


def test_only_the_simulator_waits_for_its_downstream_which_is_every_other_service():
    assert [s.name for s in SERVICES if s.waits_for_downstream] == ["simulator"]
    assert downstream_of("simulator") == ("decoder", "inference", "self_supervision", "trainer")
    # Footholds, then batches, then weights: the learning loop is downstream of each of its parts.
    assert downstream_of("decoder") == ("inference", "self_supervision", "trainer")
    assert downstream_of("trainer") == ("inference", "self_supervision")
    assert downstream_of("inference") == ("self_supervision", "trainer")


def test_only_the_decoder_hears_every_robot():
    assert [s.name for s in SERVICES if s.multi_robot] == ["decoder"]


def test_exported_json_schemas_are_current():
    files = rendered()
    on_disk = {p.name: p.read_text() for p in SCHEMA_DIR.glob("*.json")}
    assert on_disk == files, "proto/schema is stale: run `make proto`"
    index = json.loads(files["index.json"])
    assert len(index["topics"]) == len(ALL_TOPICS)
    status = status_topic("simulator")
    assert index["status"] == {"key": keys.status_pattern(), "message": "ServiceStatus", "qos": status.qos.value}
    assert "largest array" in index["frame"] and "offset -1" in index["frame"]


@pytest.mark.parametrize(
    "module, written", [("proto.export_schema", "SCHEMA_DIR"), ("shared.compose_file", "COMPOSE_PATH")]
)
def test_generators_write_when_run_bare_and_help_writes_nothing(module, written, tmp_path, monkeypatch, capsys):
    generator = importlib.import_module(module)
    target = tmp_path / "generated"
    monkeypatch.setattr(generator, written, target)  # never the checkout's own files
    with pytest.raises(SystemExit) as exit_:
        generator.main(["--help"])
    assert exit_.value.code == 0 and f"python -m {module}" in capsys.readouterr().out
    assert not target.exists()
    generator.main([])  # as `make proto` and `make compose` run them
    assert target.exists()


def test_building_a_core_leaves_process_settings_to_the_process(tmp_path):
    import torch

    from shared.settings import TorchServiceSettings

    before = torch.get_num_threads()
    other = before + 1
    try:
        for name, extra in (("decoder", {}), ("inference", {}), ("trainer", {"checkpoint_path": tmp_path / "t.pt"})):
            module = importlib.import_module(f"services.{name}.service")
            settings = module.Settings(torch_threads=other, **extra)
            assert isinstance(settings, TorchServiceSettings), name
            module.build_core(settings).close()
            assert torch.get_num_threads() == before, f"building the {name} core changed torch's threads"
            settings.configure_process()
            assert torch.get_num_threads() == other
            torch.set_num_threads(before)
    finally:
        torch.set_num_threads(before)


def test_process_configured_restores_the_callers_setting_even_on_error():
    import pytest
    import torch

    from services.trainer.service import Settings

    before = torch.get_num_threads()
    with pytest.raises(RuntimeError), Settings(torch_threads=before + 1).process_configured():
        assert torch.get_num_threads() == before + 1
        raise RuntimeError("inside")
    assert torch.get_num_threads() == before
