"""--lsl-markers when the experiment's outlet goes away and comes back (PsychoPy restarted)."""

from __future__ import annotations

import asyncio
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from facestream.service.annotations import LslMarkerSource
from facestream.service.lsl_config import LOCAL_LSL_CONFIG
from service_helpers import LineRecorder, local_lsl_config


class _Hub:
    def __init__(self) -> None:
        self.texts: list[str] = []

    def annotate(self, text: str, receive_ns: int, source: str) -> None:
        self.texts.append(text)


@pytest.fixture
def local_lsl() -> Iterator[None]:
    with local_lsl_config():  # this machine only
        yield


async def _until(predicate, timeout_s: float) -> bool:
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not predicate():
        if asyncio.get_running_loop().time() > deadline:
            return False
        await asyncio.sleep(0.05)
    return True


@pytest.mark.asyncio
async def test_a_new_outlet_of_the_same_name_is_found_again(local_lsl: None) -> None:
    pylsl = pytest.importorskip("pylsl")
    name = f"facestream-markers-rc-{os.getpid()}"

    def outlet(source_id: str):
        info = pylsl.StreamInfo(
            name, "Markers", 1, pylsl.IRREGULAR_RATE, pylsl.cf_string, source_id
        )
        return pylsl.StreamOutlet(info)

    hub = _Hub()
    said: list[str] = []
    source = LslMarkerSource(name, hub, say=said.append, resolve_s=0.5)  # type: ignore[arg-type]
    first = outlet("")  # no source id: liblsl cannot recover it by itself
    task = asyncio.create_task(source.run())
    try:
        assert await asyncio.to_thread(source.connected.wait, 15.0)
        first.push_sample(["block 1"])
        assert await _until(lambda: hub.texts == ["block 1"], 10.0)
        del first  # PsychoPy quits between blocks
        second = outlet("")
        assert await _until(lambda: "lost" in source.state or len(said) > 2, 20.0), said
        assert await asyncio.to_thread(source.connected.wait, 20.0)
        second.push_sample(["block 2"])
        assert await _until(lambda: hub.texts == ["block 1", "block 2"], 10.0), (hub.texts, said)
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task


class _FakePylsl:
    """Stands in for pylsl: each resolve records which LSL config liblsl would read."""

    def __init__(self) -> None:
        self.seen: list[tuple[str | None, str | None]] = []  # (LSLAPICFG, its text)

    def resolve_byprop(self, prop: str, value: str, minimum: int, timeout: float) -> list[Any]:
        named = os.environ.get("LSLAPICFG")
        text = Path(named).read_text() if named and os.path.exists(named) else None
        self.seen.append((named, text))
        time.sleep(0.01)
        return []


async def _resolve_once(monkeypatch: pytest.MonkeyPatch, **kwargs: Any) -> tuple[Any, list[str]]:
    fake = _FakePylsl()
    monkeypatch.setitem(sys.modules, "pylsl", fake)
    said: list[str] = []
    hub: Any = _Hub()
    source = LslMarkerSource("psychopy", hub, say=said.append, resolve_s=0.01, **kwargs)
    task = asyncio.create_task(source.run())
    try:
        assert await _until(lambda: bool(fake.seen), 10.0), said
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    return fake.seen[0], said


@pytest.mark.asyncio
async def test_the_markers_inlet_resolves_with_the_local_config_without_lsl(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    # --lsl-markers without --lsl: no outlet wrote the config; the source does.
    monkeypatch.delenv("LSLAPICFG", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    (named, text), said = await _resolve_once(monkeypatch)
    assert named is not None and named.startswith(str(tmp_path)), said
    assert text == LOCAL_LSL_CONFIG
    assert said[0] == f"lsl-markers psychopy: local-only LSL config {named}"
    # Released when the source stops: no file, no variable.
    assert list(tmp_path.glob("facestream-lsl-*.cfg")) == [] and "LSLAPICFG" not in os.environ


@pytest.mark.asyncio
async def test_the_markers_inlet_keeps_the_lab_config_with_allow_remote(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.delenv("LSLAPICFG", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    seen, said = await _resolve_once(monkeypatch, allow_remote=True)
    assert seen == (None, None) and said[0] == "lsl-markers psychopy: lab LSL config"
    assert list(tmp_path.glob("facestream-lsl-*.cfg")) == []


def test_serve_hands_allow_remote_to_the_markers_source(model: Any) -> None:
    from facestream.service.config import ServeConfig
    from facestream.service.server import StreamServer

    for allow_remote in (False, True):
        config = ServeConfig(
            model="in-memory",
            source=("udp://127.0.0.1:0",),
            lsl_markers="psychopy",
            allow_remote=allow_remote,
        ).validate()
        source = StreamServer(config, model, out=LineRecorder()).lsl_markers
        assert source is not None and source.allow_remote is allow_remote
