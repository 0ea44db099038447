"""--lsl-markers when the experiment's outlet goes away and comes back (PsychoPy restarted)."""

from __future__ import annotations

import asyncio
import os
from collections.abc import Iterator

import pytest
from facestream.service.annotations import LslMarkerSource
from service_helpers import local_lsl_config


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
        info = pylsl.StreamInfo(name, "Markers", 1, pylsl.IRREGULAR_RATE, pylsl.cf_string,
                                source_id)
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
