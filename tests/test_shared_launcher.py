"""The launcher's refusals: ports a running stack holds, and a stack that would run without a service."""

from __future__ import annotations

import dataclasses
import logging
import socket

import pytest

from shared import launcher as launcher_module
from shared.launcher import Launcher, PortTaken, refuse_taken_ports
from shared.loopback_peers import free_port
from shared.service_table import EXIT_CANNOT_START, spec


def test_a_port_of_the_table_that_something_listens_on_is_refused_before_anything_starts():
    port = free_port()
    decoder = dataclasses.replace(spec("decoder"), port=port)
    refuse_taken_ports([decoder], {})  # free: nothing to say
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", port))
        holder.listen()
        with pytest.raises(PortTaken, match=f"^port {port} \\(decoder\\) already taken: another `ptp up`"):
            refuse_taken_ports([decoder], {})
        refuse_taken_ports([decoder], {"PTP_ZENOH_LISTEN": "tcp/127.0.0.1:0"})  # its own ports: not the table's
        refuse_taken_ports([decoder], {"PTP_ZENOH_MODE": "client"})  # a client listens on none
        with pytest.raises(PortTaken, match=f"^port {port} \\(decoder\\) already taken"):  # the one it is given
            refuse_taken_ports([decoder], {"PTP_ZENOH_LISTEN": f"tcp/0.0.0.0:{port}"})


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7999", "tcp/[::]:7999", "tcp/myhost:7999#iface=lo"])
def test_one_fixed_listen_port_for_several_services_is_refused(endpoint):
    specs = [spec("decoder"), spec("inference")]
    with pytest.raises(PortTaken, match="PTP_ZENOH_LISTEN gives all 2 services started here port 7999: start one"):
        refuse_taken_ports(specs, {"PTP_ZENOH_LISTEN": endpoint})


@pytest.mark.parametrize(
    "endpoint", ["tcp/999.1.1.1:7999", "tcp/10.255.255.1:7999", "udp/0.0.0.0:7999", "tcp/myhost:7999"]
)
def test_a_listen_endpoint_that_is_not_this_hosts_loopback_is_not_probed(endpoint, monkeypatch):
    # A probe of another address may be answered by something on the way, not by a listener here.
    def probed(*where):
        raise AssertionError(f"probed {where}")

    monkeypatch.setattr(launcher_module, "_listening", probed)
    refuse_taken_ports([spec("decoder")], {"PTP_ZENOH_LISTEN": endpoint})


@pytest.mark.parametrize("host", ["[::1]", "[::]"])
def test_a_port_taken_on_ipv6_loopback_is_refused(host):
    try:
        holder = socket.socket(socket.AF_INET6)
        holder.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback here")
    with holder:
        holder.listen()
        port = holder.getsockname()[1]
        with pytest.raises(PortTaken, match=f"^port {port} \\(decoder\\) already taken"):
            refuse_taken_ports([spec("decoder")], {"PTP_ZENOH_LISTEN": f"tcp/{host}:{port}"})


def test_ptp_up_with_a_zenoh_mode_the_services_refuse_says_so_in_a_line(monkeypatch, capfd):
    monkeypatch.setenv("PTP_ZENOH_MODE", "router")
    with pytest.raises(SystemExit) as exit_:
        launcher_module.main(["decoder", "--no-status"])
    assert exit_.value.code == EXIT_CANNOT_START
    err = capfd.readouterr().err
    assert "msg=cannot start: PTP_ZENOH_MODE must be 'peer' or 'client', not 'router'" in err and "Traceback" not in err


def test_ptp_up_beside_a_running_stack_exits_2_at_once_starting_nothing(monkeypatch, capfd):
    port = free_port()
    monkeypatch.setattr(launcher_module, "spec", lambda name: dataclasses.replace(spec(name), port=port))
    started = []
    monkeypatch.setattr(launcher_module.ManagedProcess, "start", lambda self: started.append(self))
    monkeypatch.delenv("PTP_ZENOH_LISTEN", raising=False)
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", port))
        holder.listen()
        with pytest.raises(SystemExit) as exit_:
            launcher_module.main(["decoder", "--no-status"])
    assert exit_.value.code == EXIT_CANNOT_START and not started
    assert f"msg=cannot start: port {port} (decoder) already taken" in capfd.readouterr().err


def test_a_service_that_cannot_start_stops_the_others(tmp_path, monkeypatch, caplog):
    # Stand-ins: the trainer exits as one that cannot start does; the decoder would run on.
    script = {"trainer": f"raise SystemExit({EXIT_CANNOT_START})", "decoder": "import time; time.sleep(60)"}
    monkeypatch.setattr(launcher_module, "service_command", lambda s: ["python", "-c", script[s.name]])
    caplog.set_level(logging.INFO, logger="launcher")
    launcher = Launcher(["decoder", "trainer"], env={"PTP_ZENOH_LISTEN": "tcp/127.0.0.1:0"}, log_dir=tmp_path)
    th = launcher.start()
    th.join(30)  # by itself
    assert not th.is_alive()
    decoder, trainer = launcher.processes
    assert trainer.given_up and not decoder.given_up and decoder.proc.poll() is not None
    assert "trainer cannot start: stopping the others" in caplog.text
    assert "stopping 1 services" in caplog.text
