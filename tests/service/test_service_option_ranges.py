"""Every numeric option of ``facestream serve`` has a range, and record times are not trusted.

The cases come from an adversarial run against the server: ``--reconnect-max-s 0``
retried a missing device in a busy loop (100 % CPU, megabytes of log a
second), ``--speed nan`` ended in a traceback, ``--osc 127.0.0.1:0`` was taken
as a destination (an error per datagram), and a CRC-valid replay record
stamped 2**64 - 1 us stalled a speed-1 replay for ever. Each bad value is
checked on the command line (usage error, exit 2) and in a TOML file (bad
input, exit 1, the message names the file), always as one error line naming
the option and its range.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
from pathlib import Path

import pytest
from facestream.protocol.marker_packet import encode_packet
from facestream.protocol.replay_log import LogHeader
from facestream.service.cli import main
from facestream.service.config import (
    OPTION_RANGES,
    ConfigError,
    OptionRange,
    ServeConfig,
    merge_config,
)
from facestream.service.logfile import LogWriter, read_log
from facestream.service.replay_source import schedule_records
from service_helpers import (
    build_model,
    expected_positions,
    make_frame,
    osc_messages,
    running_server,
)

LAST_US = 2**64 - 1  # the largest time a replay record can carry (u64)


def _error_lines(err: str) -> list[str]:
    assert "Traceback" not in err, err
    return [line for line in err.splitlines() if "error:" in line]


# ------------------------------------------------------------------ the table


def test_every_numeric_field_has_a_range() -> None:
    numeric = {
        f.name for f in dataclasses.fields(ServeConfig)
        if str(f.type).startswith(("int", "float"))
    }
    assert numeric == set(OPTION_RANGES)


@pytest.mark.parametrize(
    ("option_range", "text"),
    [
        (OPTION_RANGES["speed"], "0 (as fast as possible) or in 0.01..1000"),
        (OPTION_RANGES["queue_size"], "an integer in 1..1000000 frames"),
        (OPTION_RANGES["min_observed_fraction"], "in (0, 1]"),
        (OptionRange(0.05, 60.0, "s"), "in 0.05..60 s"),
    ],
)
def test_a_range_describes_itself(option_range: OptionRange, text: str) -> None:
    assert option_range.describe() == text


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("name", sorted(OPTION_RANGES))
def test_no_range_accepts_nan_or_infinity(name: str, value: float) -> None:
    assert OPTION_RANGES[name].problem(value) is not None


# ------------------------------------------------------------------ command line

# (option, value): one bad value per line; the message must give the range.
BAD_CLI_VALUES = [
    ("--speed", "nan"), ("--speed", "inf"), ("--speed", "-1"), ("--speed", "0.001"),
    ("--speed", "1e9"),
    ("--reconnect-max-s", "0"), ("--reconnect-max-s", "-1"), ("--reconnect-max-s", "nan"),
    ("--reconnect-max-s", "0.001"), ("--reconnect-max-s", "1e9"),
    ("--reconnect-min-s", "0"), ("--reconnect-min-s", "nan"), ("--reconnect-min-s", "1e3"),
    ("--status-interval", "-1"), ("--status-interval", "nan"), ("--status-interval", "inf"),
    ("--status-interval", "1e-9"),
    ("--queue-size", "0"), ("--queue-size", "-5"), ("--queue-size", "2000000"),
    ("--min-observed-fraction", "0"), ("--min-observed-fraction", "1.5"),
    ("--min-observed-fraction", "nan"), ("--min-observed-fraction", "-0.1"),
    ("--render-size", "8"), ("--render-size", "5000"),
    ("--loop-replay", "0"), ("--loop-replay", "-3"),
]

OPTION_NAMES = {
    "--speed": "speed", "--reconnect-max-s": "reconnect_max_s",
    "--reconnect-min-s": "reconnect_min_s", "--status-interval": "status_interval",
    "--queue-size": "queue_size", "--min-observed-fraction": "min_observed_fraction",
    "--render-size": "render_size", "--loop-replay": "loop_replay",
}


def _serve(tmp_path: Path, *extra: str) -> list[str]:
    # The model and the log need not exist: option values are checked first.
    return ["serve", "--model", str(tmp_path / "m.npz"), "--source",
            f"replay://{tmp_path / 's.log'}", *extra]


@pytest.mark.parametrize(("option", "value"), BAD_CLI_VALUES)
def test_a_bad_number_on_the_command_line_is_a_usage_error(
    option: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(_serve(tmp_path, option, value)) == 2
    (line,) = _error_lines(capsys.readouterr().err)
    assert line.startswith(f"facestream serve: error: argument {option}: must be ")
    assert OPTION_RANGES[OPTION_NAMES[option]].describe() in line


@pytest.mark.parametrize(
    ("option", "value", "expected"),
    [
        ("--queue-size", "lots", "expected an integer, got 'lots'"),
        ("--queue-size", "1.5", "expected an integer, got '1.5'"),
        ("--render-size", "1e3", "expected an integer, got '1e3'"),
        ("--speed", "fast", "expected a number, got 'fast'"),
        ("--osc", "127.0.0.1:0", "port 0 is outside 1..65535"),
        ("--osc", "127.0.0.1:70000", "port 70000 is outside 1..65535"),
        ("--osc", "localhost", "is not HOST:PORT"),
        ("--osc-prefix", "face", "must start with '/'"),
        ("--osc-prefix", "/fa ce", "reserves"),
    ],
)
def test_a_malformed_value_on_the_command_line_is_a_usage_error(
    option: str, value: str, expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(_serve(tmp_path, option, value)) == 2
    (line,) = _error_lines(capsys.readouterr().err)
    assert line.startswith(f"facestream serve: error: argument {option}: ")
    assert expected in line


def test_reconnect_max_below_min_is_refused(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    argv = _serve(tmp_path, "--reconnect-min-s", "1", "--reconnect-max-s", "0.5")
    assert main(argv) == 1
    (line,) = _error_lines(capsys.readouterr().err)
    assert "reconnect_max_s (0.5 s) must be at least reconnect_min_s (1 s)" in line


# ------------------------------------------------------------------ TOML file

BAD_TOML_VALUES = [
    ("speed", "nan"), ("speed", "inf"), ("speed", "-inf"), ("speed", "-1"), ("speed", "1e9"),
    ("reconnect_max_s", "0"), ("reconnect_max_s", "-1.0"), ("reconnect_max_s", "nan"),
    ("reconnect_min_s", "0"),
    ("status_interval", "-1"), ("status_interval", "nan"), ("status_interval", "inf"),
    ("queue_size", "0"), ("queue_size", "9223372036854775807"),
    ("min_observed_fraction", "0"), ("min_observed_fraction", "nan"),
    ("min_observed_fraction", "1.01"),
    ("render_size", "0"), ("render_size", "100000"),
    ("loop_replay", "0"),
]


def _toml(tmp_path: Path, line: str) -> Path:
    cfg = tmp_path / "serve.toml"
    cfg.write_text(f'model = "m.npz"\nsource = "replay://s.log"\n{line}\n')
    return cfg


@pytest.mark.parametrize(("key", "value"), BAD_TOML_VALUES)
def test_a_bad_number_in_the_config_file_is_one_line_naming_file_and_key(
    key: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _toml(tmp_path, f"{key} = {value}")
    assert main(["serve", "--config", str(cfg)]) == 1
    (line,) = _error_lines(capsys.readouterr().err)
    assert f"serve.toml: {key} must be {OPTION_RANGES[key].describe()}, got " in line
    with pytest.raises(ConfigError, match=rf"serve\.toml: {key} must be "):
        merge_config({"config": str(cfg)})


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ('osc = "127.0.0.1:0"', "serve.toml: osc '127.0.0.1:0': port 0 is outside 1..65535"),
        ('osc = ["127.0.0.1:9000", ":0"]', "serve.toml: osc ':0': port 0 is outside 1..65535"),
        ('osc_prefix = "face"', "serve.toml: osc_prefix: OSC address 'face' must start with"),
        ("reconnect_min_s = 2.0\nreconnect_max_s = 1.0", "must be at least reconnect_min_s"),
    ],
)
def test_a_bad_target_in_the_config_file_is_refused(
    line: str, expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["serve", "--config", str(_toml(tmp_path, line))]) == 1
    (error,) = _error_lines(capsys.readouterr().err)
    assert expected in error


def test_the_range_ends_and_the_special_values_are_accepted(tmp_path: Path) -> None:
    cfg = _toml(tmp_path, "speed = 0\nstatus_interval = 0\nmin_observed_fraction = 1\n"
                          "reconnect_min_s = 0.05\nreconnect_max_s = 0.05\nqueue_size = 1\n"
                          "render_size = 4096\nloop_replay = 1\nosc = \"127.0.0.1:65535\"")
    config = merge_config({"config": str(cfg)})
    assert (config.speed, config.status_interval, config.min_observed_fraction) == (0.0, 0.0, 1.0)
    assert config.reconnect_max_s == config.reconnect_min_s == 0.05
    wide = merge_config({"config": str(cfg), "speed": 1000.0, "queue_size": 1_000_000})
    assert (wide.speed, wide.queue_size) == (1000.0, 1_000_000)


def test_code_that_builds_a_config_gets_the_same_checks() -> None:
    base = ServeConfig(model="m", source=("udp://:1",))
    with pytest.raises(ConfigError, match=r"speed must be 0 \(as fast as possible\) or in"):
        dataclasses.replace(base, speed=math.nan).validate()
    with pytest.raises(ConfigError, match=r"reconnect_max_s must be in 0\.05\.\.3600 s, got 0"):
        dataclasses.replace(base, reconnect_max_s=0).validate()
    with pytest.raises(ConfigError, match=r"queue_size must be an integer in 1\.\.1000000"):
        dataclasses.replace(base, queue_size=2.5).validate()
    with pytest.raises(ConfigError, match="port 0 is outside 1..65535"):
        dataclasses.replace(base, osc=("127.0.0.1:0",)).validate()
    with pytest.raises(ConfigError, match="lsl_name must not be empty"):
        dataclasses.replace(base, lsl_name="").validate()


# ------------------------------------------------------------------ record times


@pytest.mark.parametrize(
    ("times", "offsets", "jumps", "first"),
    [
        ([0, 10, 20, 30], [0, 10, 20, 30], 0, None),
        ([5, 15, 15, 25], [0, 10, 10, 20], 0, None),  # equal times are regular
        ([0, 10, 20, LAST_US, 40, 50], [0, 10, 20, 30, 40, 50], 2, (3, LAST_US - 20)),
        ([100, 110, 50, 60], [0, 10, 20, 30], 1, (2, -60)),  # backwards: rebased
        ([0, 10, 10 + 3_600_000_001, 3_600_000_021], [0, 10, 20, 30], 1, (2, 3_600_000_001)),
        ([0, 10, 10 + 3_600_000_000], [0, 10, 3_600_000_010], 0, None),  # exactly the maximum
        ([7], [0], 0, None),
        ([0, -5, 10**30], [0, 0, 0], 2, (1, -5)),  # no regular gap at all: period 0
    ],
)
def test_irregular_record_gaps_are_replaced_by_one_period(times, offsets, jumps, first) -> None:
    schedule = schedule_records(times)
    assert schedule.offsets_us == offsets
    assert (schedule.jumps, schedule.first_jump) == (jumps, first)


def test_the_jump_is_reported_in_one_line() -> None:
    schedule = schedule_records([0, 8333, LAST_US, 3 * 8333, 4 * 8333])
    line = schedule.describe_jumps("replay s.log")
    assert line == ("replay s.log: record 3 of 5 jumps 1.84e+13 s ahead in time; playing it one "
                    "period (8.33 ms) after the previous one (1 more such record)")
    assert schedule_records([0, 1, 2]).describe_jumps("x") is None


@pytest.mark.asyncio
async def test_a_record_at_the_end_of_time_does_not_stall_a_speed_1_replay(tmp_path: Path) -> None:
    model = build_model()
    log = tmp_path / "jump.log"
    header = LogHeader(layout_name=model.layout.name, rate_hz=120.0, source="test",
                       framing="udp", start_unix_ns=0)
    n = 30
    with LogWriter(log, header) as w:
        for i in range(n):
            w.append(LAST_US if i == 10 else i * 8333, encode_packet(make_frame(model, i)))
    result = read_log(log)  # CRC-valid: the reader takes the time as it is
    assert result.corrupt_records == 0 and result.records[10].receive_time_us == LAST_US
    async with (
        asyncio.timeout(15),
        running_server(model, sources=[f"replay://{log}?speed=1"], status_interval=0) as srv,
    ):
        summary = await srv.wait_stopped()
        await srv.wait_for_frames(n)
    assert summary.reason == "end of replay" and summary.frames_in == n
    numbers = [osc_messages(d)["/face/frame"][0] for d in srv.datagrams]
    assert numbers == list(range(n))  # every record, in order, none lost
    for d, i in zip(srv.datagrams, numbers, strict=True):
        markers = osc_messages(d)["/face/markers"]
        assert markers == pytest.approx(expected_positions(model, i).reshape(-1), abs=1e-3)
    jumps = srv.out.matching(lambda line: "jumps" in line)
    assert len(jumps) == 1 and "record 11 of 30 jumps 1.84e+13 s ahead" in jumps[0]

