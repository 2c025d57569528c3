"""Services as real processes: clean shutdown on signals, restart with back-off, settings sources."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest

from proto import keys
from shared.launcher import Launcher
from shared.loopback_peers import free_port, peer, peer_env, service_process

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_service_stops_cleanly_within_2_s(tmp_path, signum):
    port, watcher_port = free_port(), free_port()
    watcher = peer(watcher_port, [port])
    store = ["--store-path", str(tmp_path / "graph.sqlite")]
    proc = service_process("services.self_supervision", store, port, [watcher_port])
    try:
        token = keys.liveliness("robot0", "self_supervision")
        end = time.monotonic() + 60
        while token not in watcher.alive(keys.liveliness_pattern(), 0.5):
            assert time.monotonic() < end and proc.poll() is None, "service did not come up"
            time.sleep(0.2)
        t0 = time.monotonic()
        proc.send_signal(signum)
        assert proc.wait(5) == 0
        assert time.monotonic() - t0 < 2.0
        end = time.monotonic() + 5
        while token in watcher.alive(keys.liveliness_pattern(), 0.5):  # its token is withdrawn
            assert time.monotonic() < end
    finally:
        if proc.poll() is None:
            proc.kill()
        watcher.close()


def test_ptp_up_takes_its_options_between_the_names_too():
    from shared.launcher import parse_args

    args = parse_args(["decoder", "--no-status", "inference", "--log-dir", "logs"])
    assert args.services == ["decoder", "inference"] and args.no_status and str(args.log_dir) == "logs"


@pytest.mark.parametrize(
    "names, says",
    [(["decoder", "decoder"], "named more than once: decoder"), (["decodr"], "no such service: decodr")],
)
def test_ptp_up_refuses_a_service_named_twice_or_unknown_before_starting_any(names, says, capsys):
    from shared.launcher import parse_args

    with pytest.raises(SystemExit) as exit_:
        parse_args(names)
    assert exit_.value.code == 2 and f"ptp up: error: {says}" in capsys.readouterr().err


@pytest.mark.parametrize("vx", ["9", "nan", "-3.5"])
def test_ptp_command_refuses_a_velocity_no_command_can_carry_in_one_line(vx, capsys):
    from shared.ptp_command import main

    with pytest.raises(SystemExit) as exit_:
        main(["command", vx, "0", "0"])
    assert exit_.value.code == 2 and f"argument vx: {vx}: must be a number from -3 to 3" in capsys.readouterr().err


def test_launcher_restarts_a_crashing_service_with_back_off(tmp_path, monkeypatch):
    from shared import launcher as launcher_module

    monkeypatch.setattr(launcher_module, "MAX_LOG_BYTES", 5000)
    (tmp_path / "decoder.log").write_bytes(b"an old run's lines\n" * 500)  # beyond the cap: set aside at start
    taken = free_port()
    holder = peer(taken, [])  # the decoder's listen port is taken: its session cannot open, exit 1
    # Taken after the launcher looked (refuse_taken_ports would refuse it before): as a port is
    # that another program takes while the stack runs.
    monkeypatch.setattr(launcher_module, "refuse_taken_ports", lambda specs, env: None)
    launcher = Launcher(["decoder"], env=peer_env(taken, []), log_dir=tmp_path)
    th = launcher.start()
    try:
        end = time.monotonic() + 60
        while launcher.processes[0].restarts < 2:
            assert time.monotonic() < end, "no restart seen"
            time.sleep(0.2)
        p = launcher.processes[0]
        assert p.backoff_s >= 4.0 and not p.given_up  # doubled after each crash
        log = (tmp_path / "decoder.log").read_text()
        assert "decoder: cannot open its Zenoh session yet (exit 1: to be restarted)" in log
        assert "is another decoder running?" in log
        assert "an old run's lines" not in log and (tmp_path / "decoder.log.1").read_bytes().count(b"old run") == 500
    finally:
        launcher.request_stop()
        th.join(10)
        holder.close()
    assert not th.is_alive()


def test_the_launcher_says_when_it_starts_stopping_and_when_all_have_stopped(tmp_path, monkeypatch, caplog):
    import logging

    from shared import launcher as launcher_module

    monkeypatch.setattr(launcher_module, "STOP_GRACE_S", 0.5)
    # Stand-ins for the services: the decoder's ignores SIGTERM, so only a kill stops it.
    ignore = "import signal; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
    script = "print('ready', flush=True); import time; time.sleep(60)"
    monkeypatch.setattr(
        launcher_module,
        "service_command",
        lambda s: ["python", "-c", (ignore if s.name == "decoder" else "") + script],
    )
    caplog.set_level(logging.INFO, logger="launcher")
    monkeypatch.setattr(launcher_module, "refuse_taken_ports", lambda specs, env: None)  # stand-ins listen on none
    launcher = Launcher(["decoder", "inference"], log_dir=tmp_path)
    th = launcher.start()
    try:
        end = time.monotonic() + 30
        for log in (tmp_path / "decoder.log", tmp_path / "inference.log"):
            while not (log.exists() and "ready" in log.read_text()):  # its SIGTERM handler is set
                assert time.monotonic() < end, f"{log.name}: it did not start"
                time.sleep(0.05)
    finally:
        launcher.request_stop()
        # The demo's own stop, while run's waits out the decoder's grace period: it waits, then has nothing to say.
        time.sleep(0.3)
        overlapping = threading.Thread(target=launcher.stop)
        overlapping.start()
        th.join(10)
        overlapping.join(10)
    assert not th.is_alive()
    said = [r.getMessage() for r in caplog.records if "stop" in r.getMessage()]
    assert len(said) == 3 and said[0] == "stopping 2 services" and said[-1].startswith("stopped 2 services in ")
    assert said[-1].endswith(" s; killed after the 0.5 s grace period: decoder")
    launcher.stop()  # again, after both: nothing left to stop, nothing said
    assert [r.getMessage() for r in caplog.records if "stop" in r.getMessage()] == said


def test_a_log_is_set_aside_while_its_service_still_runs(tmp_path, monkeypatch):
    import subprocess
    import sys

    from shared import launcher as launcher_module

    monkeypatch.setattr(launcher_module, "MAX_LOG_BYTES", 5000)
    path = tmp_path / "svc.log"
    # Three batches of 6 KB, each once told to go on: the test, not the scheduler, says when.
    writer = (
        "import sys\nfor b in range(3):\n    sys.stdin.readline()\n    print(f'batch {b} ' + 'x' * 6000, flush=True)"
    )
    with open(path, "ab") as out:  # as the launcher hands it to a service
        proc = subprocess.Popen([sys.executable, "-c", writer], stdin=subprocess.PIPE, stdout=out, text=True)
    for batch in range(3):
        size = path.stat().st_size
        proc.stdin.write("go\n")
        proc.stdin.flush()
        deadline = time.monotonic() + 20
        while path.stat().st_size == size:  # until the batch is in
            assert proc.poll() is None and time.monotonic() < deadline, "the writer stopped writing"
            time.sleep(0.01)
        assert launcher_module.set_aside_if_large(path)  # as the launcher's poll does
        assert path.stat().st_size == 0 and (tmp_path / "svc.log.1").read_text().startswith(f"batch {batch} ")
    proc.stdin.close()
    assert proc.wait(20) == 0
    path.unlink()
    assert launcher_module.set_aside_if_large(path)  # a removed log: nothing to do


def test_a_failed_set_aside_keeps_the_old_log_whole(tmp_path, monkeypatch):
    import shutil

    from shared import launcher as launcher_module

    monkeypatch.setattr(launcher_module, "MAX_LOG_BYTES", 10)
    path, aside = tmp_path / "svc.log", tmp_path / "svc.log.1"
    path.write_text("a log over the cap\n")
    aside.write_text("the old log\n")

    def full_disk(src, dst):
        with open(dst, "w") as f:
            f.write("par")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(shutil, "copyfile", full_disk)
    assert not launcher_module.set_aside_if_large(path)
    assert aside.read_text() == "the old log\n" and path.read_text() == "a log over the cap\n"


@pytest.mark.parametrize("log_dir", [True, False], ids=["log-dir", "terminal"])
def test_a_service_that_cannot_start_says_why_in_a_line_and_is_not_restarted(tmp_path, log_dir, caplog, capfd):
    env = {"PTP_DECODER_FRICTION_CHECKPOINT": str(tmp_path / "missing.pt"), **peer_env(free_port(), [])}
    launcher = Launcher(["decoder"], env=env, log_dir=tmp_path if log_dir else None)
    th = launcher.start()
    th.join(60)  # every service gave up: the launcher stops by itself
    assert not th.is_alive()
    p = launcher.processes[0]
    assert p.given_up and p.restarts == 0
    # Without --log-dir the service writes to the launcher's terminal, and the launcher points there.
    said = (tmp_path / "decoder.log").read_text() if log_dir else capfd.readouterr().err
    assert "decoder: cannot start: FileNotFoundError" in said and "missing.pt" in said
    assert "Traceback" not in said
    where = f"its log {tmp_path / 'decoder.log'} says why" if log_dir else "its output above says why"
    assert f"decoder cannot start with its settings or files ({where}): not restarting" in caplog.text


def test_settings_come_from_defaults_env_and_cli(monkeypatch):
    from services.decoder.service import Settings

    assert Settings().contact_min == 3
    monkeypatch.setenv("PTP_DECODER_CONTACT_MIN", "4")
    assert Settings().contact_min == 4
    assert Settings(_cli_parse_args=["--contact-min", "2"]).contact_min == 2
    with pytest.raises(ValueError):
        Settings(_cli_parse_args=["--contact-min", "-1"])


def test_settings_that_fail_validation_say_why_in_one_line_field_by_field(capsys):
    from services.decoder.service import Settings
    from shared.service_main import _cannot_start

    with pytest.raises(ValueError) as invalid:  # pydantic's report of these is 7 lines and 2 URLs
        Settings(_cli_parse_args=["--contact-min", "0", "--runtime", "jit"])
    with pytest.raises(SystemExit) as exit_:
        _cannot_start("decoder", invalid.value, 2)
    assert exit_.value.code == 2
    assert capsys.readouterr().err == (
        "decoder: cannot start: ValidationError: contact_min: Input should be greater than or equal to 1; "
        "runtime: Input should be 'compiled' or 'torch'\n"
    )
    with pytest.raises(SystemExit):  # any other exception as it says itself
        _cannot_start("decoder", FileNotFoundError("no such file: missing.pt"), 2)
    assert capsys.readouterr().err == "decoder: cannot start: FileNotFoundError: no such file: missing.pt\n"


def test_a_misspelled_setting_in_the_environment_is_refused_with_the_name_it_meant():
    from services.decoder.service import Settings

    Settings.refuse_unknown_environment({"PTP_DECODER_CONTACT_MIN": "4", "PTP_SIMULATOR_SEED": "1", "HOME": "/"})
    with pytest.raises(ValueError, match="PTP_DECODER_CONTCT_MIN names no setting.*PTP_DECODER_CONTACT_MIN"):
        Settings.refuse_unknown_environment({"PTP_DECODER_CONTCT_MIN": "4"})
    with pytest.raises(ValueError, match="ptp_decoder_xyz names no setting of this service$"):
        Settings.refuse_unknown_environment({"ptp_decoder_xyz": "1"})  # names are not case-sensitive
    # The process-wide variables (compose sets them) are checked too, and the log format's value.
    Settings.refuse_unknown_environment({"PTP_ZENOH_MODE": "client", "PTP_LOG_FORMAT": "json", "PTP_LAUNCHER_PID": "1"})
    with pytest.raises(ValueError, match=r"PTP_ZENOH_MOD names nothing ptp reads \(did you mean PTP_ZENOH_MODE\?\)"):
        Settings.refuse_unknown_environment({"PTP_ZENOH_MOD": "client"})
    with pytest.raises(
        ValueError,
        match=r"PTP_TRAINR_LEARNING_RATE names nothing ptp reads \(did you mean PTP_TRAINER_LEARNING_RATE\?\)",
    ):
        Settings.refuse_unknown_environment({"PTP_TRAINR_LEARNING_RATE": "0.01"})  # another service's, misspelled
    with pytest.raises(ValueError, match="PTP_LOGFORMAT names nothing ptp reads"):
        Settings.refuse_unknown_environment({"PTP_LOGFORMAT": "json"})
    with pytest.raises(ValueError, match=r"ptp_zenoh_mode names nothing ptp reads \(did you mean PTP_ZENOH_MODE\?\)"):
        Settings.refuse_unknown_environment({"ptp_zenoh_mode": "client"})  # read in capitals only
    with pytest.raises(ValueError, match="PTP_LOG_FORMAT must be one of text, json, not 'JSON'"):
        Settings.refuse_unknown_environment({"PTP_LOG_FORMAT": "JSON"})


def test_a_missing_zenoh_config_file_or_an_unknown_setting_is_a_service_that_cannot_start(tmp_path):
    import subprocess
    import sys

    from shared.service_table import EXIT_CANNOT_START

    env = {**os.environ, "PYTHONPATH": str(ROOT), "ZENOH_CONFIG": str(tmp_path / "missing.json5")}
    done = subprocess.run(
        [sys.executable, "-m", "services.decoder"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == EXIT_CANNOT_START  # the launcher does not restart it
    assert "decoder: cannot start" in done.stderr and "Traceback" not in done.stderr

    env = {**os.environ, "PYTHONPATH": str(ROOT), "PTP_DECODER_CONTACT_MINIMUM": "4"}
    done = subprocess.run(
        [sys.executable, "-m", "services.decoder"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == EXIT_CANNOT_START
    assert "PTP_DECODER_CONTACT_MINIMUM names no setting" in done.stderr and "Traceback" not in done.stderr


def test_services_stop_when_their_launcher_is_killed(tmp_path):
    import re
    import subprocess
    import sys

    # No listen port: the launcher's status session and the decoder would share one (the decoder
    # then exits 1 on "address in use" and is gone whatever the launcher does).
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PTP_ZENOH_LISTEN": "", "PTP_ZENOH_CONNECT": ""}
    launcher = subprocess.Popen(
        [sys.executable, "-m", "shared.ptp_command", "up", "decoder"],
        cwd=ROOT,
        env=env,
        stderr=subprocess.PIPE,
        text=True,
    )
    started = None
    try:
        for line in launcher.stderr:
            started = re.search(r"started decoder \(pid (\d+)\)", line)
            if started:
                break
        assert started, "the launcher started the decoder"
        # Without --log-dir the decoder writes to the launcher's stderr: this pipe, which outlives the launcher.
        for line in launcher.stderr:
            assert "restart" not in line, line
            if "decoder running for every robot" in line:
                break
        assert "decoder running for every robot" in line, "the decoder came up"
    finally:
        launcher.kill()  # SIGKILL: no chance to stop its children itself (and none left behind if it failed)
        launcher.wait(10)
    child = int(started.group(1))

    def gone() -> bool:
        try:
            return Path(f"/proc/{child}/status").read_text().split("State:")[1].split()[0] in ("Z", "X")
        except FileNotFoundError:
            return True

    deadline = time.monotonic() + 30
    while not gone() and time.monotonic() < deadline:
        time.sleep(0.2)
    if not gone():
        os.kill(child, signal.SIGKILL)  # not left behind for the tests after this one
        raise AssertionError("the orphaned decoder kept running")
    # Stopped by the kernel's SIGTERM (asked for in service_main), not by a crash of its own.
    assert "signal SIGTERM: stopping" in launcher.stderr.read()
