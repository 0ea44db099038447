"""Options: TOML merge (command line wins), URL parsing, the status line."""

from __future__ import annotations

import math

import pytest
from facestream.service.config import (
    ConfigError,
    ServeConfig,
    load_toml,
    merge_config,
    parse_host_port,
)
from facestream.service.sources import parse_source_url
from facestream.service.status import LatencyRecorder, SinkStatus, StatusSnapshot, format_status


def test_toml_then_command_line(tmp_path):
    cfg = tmp_path / "serve.toml"
    cfg.write_text(
        'model = "m.npz"\nsource = "udp://127.0.0.1:9100"\n'
        'osc = ["127.0.0.1:9000", "127.0.0.1:9001"]\nosc-layout = "features"\n'
        "status_interval = 5\nqueue_size = 32\nlsl = true\n"
    )
    merged = merge_config({"config": str(cfg), "osc_layout": "per-marker", "queue_size": None,
                           "osc": None, "source": ["replay://x.log"]})
    assert merged.model == str(tmp_path / "m.npz")  # relative to the file
    assert merged.osc == ("127.0.0.1:9000", "127.0.0.1:9001")
    assert merged.osc_layout == "per-marker"  # command line wins
    assert merged.source == ("replay://x.log",)
    assert merged.status_interval == 5.0
    assert merged.queue_size == 32
    assert merged.lsl is True
    assert merged.record is None  # default kept


def test_serve_table_is_accepted(tmp_path):
    cfg = tmp_path / "serve.toml"
    cfg.write_text('[serve]\nmodel = "/abs/m.npz"\nsource = ["osc://127.0.0.1:9101"]\n')
    assert load_toml(cfg) == {"model": "/abs/m.npz", "source": ("osc://127.0.0.1:9101",)}


def test_unknown_key_names_the_file_and_key(tmp_path):
    cfg = tmp_path / "serve.toml"
    cfg.write_text('model = "m.npz"\nosc_layuot = "compact"\n')
    with pytest.raises(ConfigError, match=r"serve.toml: unknown option 'osc_layuot'"):
        load_toml(cfg)


def test_wrong_type_is_an_error(tmp_path):
    cfg = tmp_path / "serve.toml"
    cfg.write_text('queue_size = "big"\n')
    with pytest.raises(ConfigError, match="queue_size must be an integer"):
        load_toml(cfg)


def test_bad_toml_and_missing_file(tmp_path):
    cfg = tmp_path / "serve.toml"
    cfg.write_text("model = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(cfg)
    with pytest.raises(ConfigError, match="not found"):
        load_toml(tmp_path / "nope.toml")


def test_validation_messages():
    with pytest.raises(ConfigError, match="no model"):
        ServeConfig(source=("udp://:1",)).validate()
    with pytest.raises(ConfigError, match="no source"):
        ServeConfig(model="m").validate()
    with pytest.raises(ConfigError, match="osc_layout 'fancy'"):
        ServeConfig(model="m", source=("udp://:1",), osc_layout="fancy").validate()
    with pytest.raises(ConfigError, match="is not HOST:PORT"):
        ServeConfig(model="m", source=("udp://:1",), osc=("localhost",)).validate()


def test_host_port():
    assert parse_host_port("127.0.0.1:9000") == ("127.0.0.1", 9000)
    assert parse_host_port("[::1]:9000") == ("::1", 9000)
    with pytest.raises(ConfigError, match="outside 0..65535"):
        parse_host_port("h:70000")


@pytest.mark.parametrize(
    ("url", "kind", "target", "extra"),
    [
        ("serial:///dev/ttyUSB0?baud=921600", "serial", "/dev/ttyUSB0", {"baud": 921600}),
        ("serial://COM3?baud=115200", "serial", "COM3", {"baud": 115200}),
        ("loop://", "serial", "loop://", {}),
        ("socket://127.0.0.1:7000", "serial", "socket://127.0.0.1:7000", {}),
        ("udp://127.0.0.1:9100", "udp", "127.0.0.1", {"port": 9100}),
        ("udp://:0", "udp", "127.0.0.1", {"port": 0}),
        ("osc://127.0.0.1:9101", "osc", "127.0.0.1", {"port": 9101}),
        ("replay://replay_logs/b.log?speed=2.5", "replay", "replay_logs/b.log", {"speed": 2.5}),
        ("replay:///abs/x.log", "replay", "/abs/x.log", {"speed": 1.0}),
    ],
)
def test_source_urls(url, kind, target, extra):
    spec = parse_source_url(url)
    assert (spec.kind, spec.target) == (kind, target)
    for key, value in extra.items():
        assert getattr(spec, key) == value


@pytest.mark.parametrize(
    ("url", "match"),
    [
        ("/dev/ttyUSB0", "is not a URL"),
        ("ftp://x", "unknown scheme 'ftp'"),
        ("replay://x.log?speed=-1", r"speed must be 0 \(as fast as possible\) or in 0.01..1000"),
        ("replay://x.log?speed=fast", "speed 'fast' is not a number"),
        ("serial:///dev/ttyS0?baud=lots", "baud='lots' is not an integer"),
    ],
)
def test_bad_source_urls(url, match):
    with pytest.raises(ConfigError, match=match):
        parse_source_url(url)


def test_status_line_content():
    snap = StatusSnapshot(
        elapsed_s=12.0, frames_in=1440, frames_out=1438, rate_in_hz=120.0, corrupt=3,
        sequence_events={"gap": 2, "reset": 1}, filled=5, held=1,
        latency_p50_us=210.0, latency_p99_us=1450.0,
        sinks=(SinkStatus("osc 127.0.0.1:9000", 1438, 4, 7, "last error: refused"),),
        source_state="connected", rejected_senders=2,
    )
    line = format_status(snap)
    for piece in ("in 1440 (120.0/s) out 1438", "corrupt 3", "seq gap 2 reset 1",
                  "filled 5 held 1", "latency p50 0.210 ms p99 1.450 ms",
                  "osc 127.0.0.1:9000: sent 1438 dropped 4 errors 7 (last error: refused)",
                  "rejected senders 2", "source connected"):
        assert piece in line


def test_latency_recorder_percentiles():
    rec = LatencyRecorder(window=100)
    for us in range(1, 201):
        rec.add_ns(us * 1000)
    p50, p99, n = rec.recent_percentiles()
    assert n == 100  # only the ring
    assert 145 <= p50 <= 155 and 195 <= p99 <= 200
    assert math.isnan(rec.recent_percentiles()[0])  # nothing new since
    s50, s99 = rec.session_percentiles()
    assert s50 == 101.0 and s99 == 199.0  # upper bin edges, 1 µs bins
