"""The `ptp` tool's refusals: what it cannot do is said at once, in one line, exit 2."""

from __future__ import annotations

import pytest

from proto import keys
from proto import topics as t
from shared import ptp_command
from shared.service_table import SERVICES


def _refused(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exit_:
        ptp_command.main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2, err
    assert err.count("\n") == 1, err  # one line, no traceback
    return err.strip()


@pytest.fixture(autouse=True)
def _no_bus(monkeypatch):
    """A refusal comes before the tool opens a Zenoh session; a test that opens one fails here."""

    def no_session(*_args, **_kwargs):
        raise AssertionError("a Zenoh session was opened")

    monkeypatch.setattr(ptp_command, "ZenohBus", no_session)
    monkeypatch.setattr("shared.status_monitor.ZenohBus", no_session)  # ptp status opens its session there


@pytest.mark.parametrize(
    "key_expr, nearest",
    [
        ("ptp/robot0/decodr/estimate/*", keys.key(t.DECODER_ESTIMATE, "robot0")),  # a misspelled service
        ("ptp/robot0/trainer/stats/v1", keys.key(t.TRAINING_STATS, "robot0")),  # another schema version
        ("ptp/robot0/decoder/estimate", keys.key(t.DECODER_ESTIMATE, "robot0")),  # no version chunk
        ("ptp/*/decoder/footholds/**", keys.pattern(t.FOOTHOLD)),  # a misspelled topic, any robot
        ("ptp/*/decodr/estimate/v3", keys.pattern(t.DECODER_ESTIMATE)),  # not robot decodr's liveliness token
    ],
)
def test_echo_and_record_refuse_a_key_expression_no_ptp_key_can_match(key_expr, nearest, tmp_path, capsys):
    err = _refused(["echo", key_expr, "--timeout", "30"], capsys)
    assert err.startswith(f"ptp echo: error: {key_expr} matches no key of a v")
    assert f"did you mean {nearest}" in err
    err = _refused(["record", str(tmp_path / "rec.mcap"), "--key", key_expr, "--duration", "30"], capsys)
    assert err.startswith(f"ptp record: error: {key_expr} matches no key of a v") and nearest in err
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_a_key_expression_far_from_every_ptp_key_is_pointed_to_all_of_them(capsys):
    err = _refused(["echo", "foo/bar"], capsys)
    assert err.endswith(f"({keys.everything()} matches every one)")


@pytest.mark.parametrize(
    "key_expr",
    [
        keys.everything(),
        "ptp/robot0/**",
        "ptp/*/decoder/**",
        "ptp/robot1/*/status/*",
        *(keys.pattern(topic) for topic in t.ALL_TOPICS),
        *(keys.key(s.status_topic, "robot0") for s in SERVICES),
        keys.status_pattern(),
    ],
)
def test_a_key_expression_some_ptp_key_can_match_is_taken(key_expr):
    ptp_command.refuse_what_no_ptp_key_matches(key_expr)


@pytest.mark.parametrize(
    "key_expr", [keys.liveliness_pattern(), keys.liveliness("robot0", "decoder"), "ptp/alive/*/decodr/**"]
)
def test_liveliness_keys_are_pointed_to_ptp_status_for_a_subscriber_never_hears_them(key_expr, capsys):
    err = _refused(["echo", key_expr, "--timeout", "30"], capsys)
    assert err.endswith("(liveliness tokens are not messages: `ptp status` lists who is alive)")


@pytest.mark.parametrize(
    "argv",
    [
        ["status"],
        ["echo", keys.everything()],
        ["record", "rec.mcap"],
        ["replay", "rec.mcap"],
        ["command", "0", "0", "0"],
        ["release"],
        ["up", "decoder"],
    ],
    ids=lambda argv: argv[0],
)
@pytest.mark.parametrize(
    "variable, value, says",
    [
        (
            "PTP_ZENOH_CONECT",
            "tcp/127.0.0.1:7447",
            "PTP_ZENOH_CONECT names nothing ptp reads (did you mean PTP_ZENOH_CONNECT?)",
        ),
        ("PTP_LOG_FORMAT", "JSON", "PTP_LOG_FORMAT must be one of text, json, not 'JSON'"),
    ],
)
def test_every_tool_refuses_what_a_service_refuses_in_its_environment(argv, variable, value, says, monkeypatch, capsys):
    from shared import launcher

    monkeypatch.setattr(launcher, "main", lambda _argv: pytest.fail("the launcher was started"))
    monkeypatch.setenv(variable, value)
    assert _refused(argv, capsys) == f"ptp {argv[0]}: error: {says}"


def test_a_misspelled_service_in_a_variable_is_told_the_setting_it_meant(monkeypatch, capsys):
    from shared.settings import refuse_unknown_process_environment

    with pytest.raises(
        ValueError,
        match=r"^PTP_TRAINR_LEARNING_RATE names nothing ptp reads \(did you mean PTP_TRAINER_LEARNING_RATE\?\)$",
    ):
        refuse_unknown_process_environment({"PTP_TRAINR_LEARNING_RATE": "0.01"})
    with pytest.raises(ValueError, match=r"\(did you mean PTP_SELF_SUPERVISION_STORE_PATH\?\)$"):
        refuse_unknown_process_environment({"PTP_SELF_SUPERVISON_STORE_PATH": "x"})
    refuse_unknown_process_environment({"PTP_TRAINER_LEARNING_RATE": "0.01", "PTP_ZENOH_MODE": "client"})
    monkeypatch.setenv("PTP_DECODR_CONTACT_MIN", "4")
    err = _refused(["status"], capsys)
    assert (
        err
        == "ptp status: error: PTP_DECODR_CONTACT_MIN names nothing ptp reads (did you mean PTP_DECODER_CONTACT_MIN?)"
    )


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1, -1])
def test_ptp_command_refuses_what_the_simulators_robot_cannot_do_and_sends_nothing(axis, sign, monkeypatch, capsys):
    from services.simulator.command_schedules import COMMAND_LIMITS

    sent = []
    monkeypatch.setattr(ptp_command, "_send", lambda topic, message, robot: sent.append(message) or "key")
    limit = COMMAND_LIMITS[axis]
    beyond = ["0", "0", "0"]
    beyond[axis] = str(sign * round(limit + 0.1, 3))
    err = _refused(["command", *beyond], capsys)
    name, unit = (("vx", "m/s"), ("vy", "m/s"), ("yaw_rate", "rad/s"))[axis]
    assert err.startswith(f"ptp command: error: {name} {float(beyond[axis])} is beyond")
    assert f"(|{name}| <= {limit} {unit})" in err and err.endswith("nothing sent")
    assert sent == []
    at_the_limit = [str(sign * lim) for lim in COMMAND_LIMITS]
    ptp_command.main(["command", *at_the_limit])  # the limits themselves are the simulator's to take
    assert [(m.vx, m.vy, m.yaw_rate) for m in sent] == [tuple(sign * lim for lim in COMMAND_LIMITS)]


def test_ptp_status_help_says_what_its_exit_status_means(capsys):
    with pytest.raises(SystemExit) as exit_:
        ptp_command.main(["status", "--help"])
    assert exit_.value.code == 0
    assert "Exits 1 when no ptp service or router is reachable" in " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize(
    "variable", ["PTP_", "PTP_X", "PTP_INFERENCE", "PTP_TRAINERS", "PTP_ROBOT", "PTP_SELF_STORE_PATH"]
)
def test_a_variable_like_no_name_ptp_reads_gets_no_hint(variable):
    from shared.settings import refuse_unknown_process_environment

    with pytest.raises(ValueError, match=f"^{variable} names nothing ptp reads$"):
        refuse_unknown_process_environment({variable: "1"})
