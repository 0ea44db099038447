"""Corrupt C3D files never take the process down: the structure check, the worker, and a fuzz.

The sentence is built here from the synthetic talker, so the tests do not
depend on ``data/synth``. One invariant, as in h11's fuzz harness: a mutant
either loads or raises one ``RecordingError`` whose single line names the
file. Everything runs in this process (pytest's): a native crash that got
through would end the run, and the memory test bounds the damage a blow-up
could do here.
"""

from __future__ import annotations

import resource
import signal
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.c3d_io import (
    MarkerFileError,
    check_c3d_structure,
    read_c3d,
    read_c3d_many,
)
from facestream.calibration.c3d_worker import C3DWorkerPool, shared_pool
from facestream.calibration.layout import Layout, default_layout
from facestream.calibration.recordings import Recording, RecordingError, load_recording
from facestream.calibration.synth import write_sessions

N_MUTANTS = 300
SEED = 20240611
# The two mutants of the issue ("Never the reason a trial is lost", item 2):
# before the check knew signed description lengths, ezc3d segfaulted on the
# first and took 12.6 GB on the second.
CRASH_MUTANT = (954, 0x8A)
MEMORY_MUTANT = (1160, 0x89)


@pytest.fixture(scope="module")
def sentence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    return write_sessions(out, n_sentences=1, sessions=("a",))["a"][0]


@pytest.fixture(scope="module")
def layout() -> Layout:
    return default_layout()


def _mutant(good: bytes, offset: int, value: int) -> bytes:
    b = bytearray(good)
    b[offset] = value
    return bytes(b)


def _parameter_section_end(good: bytes) -> int:
    return 512 * (good[0] - 1 + good[512 * (good[0] - 1) + 2])


def _mutants(good: bytes) -> list[bytes]:
    """300 mutants: one-byte changes (most in the header and parameters, where
    the framing lives, some anywhere) and truncations (some inside the
    parameter section, the rest anywhere)."""
    rng = np.random.default_rng(SEED)
    params_end = _parameter_section_end(good)
    out = []
    for i in range(N_MUTANTS):
        if i < 150:
            out.append(_mutant(good, int(rng.integers(0, params_end)), int(rng.integers(256))))
        elif i < 200:
            out.append(_mutant(good, int(rng.integers(0, len(good))), int(rng.integers(256))))
        elif i < 250:
            out.append(good[: int(rng.integers(0, params_end + 512))])
        else:
            out.append(good[: int(rng.integers(0, len(good)))])
    return out


def _assert_one_line_naming(exc: BaseException, path: Path) -> None:
    text = str(exc)
    assert "\n" not in text, text
    assert str(path) in text, text


# ------------------------------------------------------------------- the fuzz


def test_every_mutant_loads_or_raises_one_line_error(
    tmp_path: Path, sentence: Path, layout: Layout
) -> None:
    good = sentence.read_bytes()
    assert isinstance(load_recording(sentence, layout), Recording)
    peak_before_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    loaded = refused = 0
    for i, data in enumerate(_mutants(good)):
        path = tmp_path / f"mutant{i:03d}.c3d"
        path.write_bytes(data)
        try:
            load_recording(path, layout)
            loaded += 1
        except RecordingError as exc:
            _assert_one_line_naming(exc, path)
            refused += 1
        path.unlink()
    assert loaded + refused == N_MUTANTS
    assert refused >= 150  # every truncation inside a frame, most framing bytes
    assert loaded >= 30  # most changes to the samples themselves are just data
    # Nothing here grew by gigabytes: a blow-up stays in a capped worker.
    peak_after_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert peak_after_kb - peak_before_kb < 512 * 1024


# --------------------------------------------------- the mutants of the issue


@pytest.mark.parametrize(
    ("mutation", "field"),
    [(CRASH_MUTANT, r"group 'DESCRIPTIONS' .*description length -1"),
     (MEMORY_MUTANT, r"parameter 'OFFSET' .*description length -119")],
    ids=["segfault_954", "memory_1160"],
)
def test_issue_mutants_are_refused_before_ezc3d(
    tmp_path: Path, sentence: Path, layout: Layout, mutation: tuple[int, int], field: str
) -> None:
    path = tmp_path / "m.c3d"
    path.write_bytes(_mutant(sentence.read_bytes(), *mutation))
    with pytest.raises(MarkerFileError, match=rf"m\.c3d: corrupt {field}") as info:
        load_recording(path, layout)
    _assert_one_line_naming(info.value, path)


@pytest.mark.parametrize("mutation", [CRASH_MUTANT, MEMORY_MUTANT], ids=["954", "1160"])
def test_worker_contains_what_ezc3d_does_with_the_issue_mutants(
    tmp_path: Path, sentence: Path, mutation: tuple[int, int]
) -> None:
    """Straight to ezc3d, past the check: an error line, and the next file loads."""
    path = tmp_path / "m.c3d"
    path.write_bytes(_mutant(sentence.read_bytes(), *mutation))
    with C3DWorkerPool(max_workers=1, memory_limit_mb=1024) as pool:
        bad, good = pool.read([path, sentence])
    assert isinstance(bad, MarkerFileError)
    assert str(bad).startswith(f"{path}: ezc3d ")
    _assert_one_line_naming(bad, path)
    assert not isinstance(good, MarkerFileError) and good.positions.shape == (365, 57, 3)


# ------------------------------------------------------------------ the worker


def test_worker_killed_by_a_signal_is_an_error_and_the_next_file_loads(sentence: Path) -> None:
    with C3DWorkerPool(max_workers=2) as pool:
        out = pool.map(signal.raise_signal, [signal.SIGSEGV, signal.SIGABRT], ["a.c3d", "b.c3d"])
        assert [str(e) for e in out] == [
            "a.c3d: ezc3d crashed reading it (signal 11, SIGSEGV)",
            "b.c3d: ezc3d crashed reading it (signal 6, SIGABRT)",
        ]
        (raw,) = pool.read([sentence])
    assert not isinstance(raw, MarkerFileError) and raw.path == sentence


def test_a_crash_in_the_shared_pool_does_not_stop_the_next_read(sentence: Path) -> None:
    (err,) = shared_pool().map(signal.raise_signal, [signal.SIGSEGV], ["x.c3d"])
    assert isinstance(err, MarkerFileError) and "signal 11" in str(err)
    assert read_c3d(sentence).n_frames == 365


def test_a_hung_worker_is_killed_after_its_time_limit(sentence: Path) -> None:
    with C3DWorkerPool(max_workers=1, timeout_s=0.5) as pool:
        started = time.monotonic()
        ok, slow = pool.map(time.sleep, [0.0, 60.0], ["ok.c3d", "slow.c3d"])
        assert time.monotonic() - started < 30.0  # nowhere near the 60 s asked for
        assert ok is None
        assert str(slow) == "slow.c3d: ezc3d took more than 0.5 s reading it"
        (raw,) = pool.read([sentence])
    assert not isinstance(raw, MarkerFileError)


def test_a_memory_blow_up_stays_in_the_capped_worker() -> None:
    with C3DWorkerPool(max_workers=1, memory_limit_mb=512) as pool:
        big, small = pool.map(bytearray, [2**31, 4], ["big.c3d", "small.c3d"])
    assert str(big) == "big.c3d: ezc3d used more than 512 MB reading it"
    assert small == bytearray(4)


def test_read_c3d_many_keeps_order_and_isolates_bad_files(tmp_path: Path, sentence: Path) -> None:
    bad = tmp_path / "bad.c3d"
    bad.write_bytes(_mutant(sentence.read_bytes(), *CRASH_MUTANT))
    missing = tmp_path / "missing.c3d"
    out = read_c3d_many([sentence, bad, missing, sentence])
    assert [type(o).__name__ for o in out] == [
        "RawMarkers", "MarkerFileError", "MarkerFileError", "RawMarkers"
    ]
    assert "missing.c3d: cannot read" in str(out[2])


# ------------------------------------------------------- the structure check


def _param_data_at(good: bytes, group: str, name: str) -> int:
    """Byte offset of a parameter's data, found by walking the records."""
    pos = 512 * (good[0] - 1) + 4
    gids: dict[int, str] = {}
    found: dict[tuple[int, str], int] = {}
    while good[pos]:
        nchar, gid = struct.unpack_from("bb", good, pos)
        name_end = pos + 2 + abs(nchar)
        label = good[pos + 2 : name_end].decode()
        (offset,) = struct.unpack_from("<H", good, name_end)
        if gid < 0:
            gids[-gid] = label
        else:
            found[(gid, label)] = name_end + 4 + good[name_end + 3]
        if offset == 0:
            break
        pos = name_end + offset
    return next(at for (g, n), at in found.items() if gids[g] == group and n == name)


@pytest.mark.parametrize(
    ("group", "name", "fmt", "value", "message"),
    [
        ("POINT", "USED", "<h", 3000, r"corrupt POINT:USED \(3000; the header says 57 points\)"),
        ("POINT", "USED", "<h", -1, r"corrupt POINT:USED \(-1"),
        ("POINT", "RATE", "<f", 1e-5, r"corrupt POINT:RATE \(1e-05 Hz"),
        ("POINT", "RATE", "<f", float("nan"), r"corrupt POINT:RATE \(nan; a finite number"),
        ("POINT", "SCALE", "<f", 1.0, r"corrupt POINT:SCALE"),
        ("POINT", "DATA_START", "<h", 9, r"corrupt POINT:DATA_START \(9; the header says block"),
        ("POINT", "FRAMES", "<h", 30000, r"truncated: the header announces 30000 frames"),
        ("ANALOG", "RATE", "<f", 1e9, r"corrupt ANALOG:RATE"),
        ("ANALOG", "USED", "<h", 5, r"corrupt ANALOG:USED or ANALOG:RATE \(5 channels"),
        ("ROTATION", "RATIO", "<h", -16384, r"corrupt ROTATION:RATIO"),
    ],
)
def test_check_names_the_field(
    tmp_path: Path, sentence: Path, group: str, name: str, fmt: str, value: float, message: str
) -> None:
    good = bytearray(sentence.read_bytes())
    struct.pack_into(fmt, good, _param_data_at(bytes(good), group, name), value)
    path = tmp_path / "f.c3d"
    path.write_bytes(bytes(good))
    with pytest.raises(MarkerFileError, match=rf"f\.c3d: {message}"):
        check_c3d_structure(path)


def test_check_accepts_the_vendor_files(vendor_c3d_dir: Path) -> None:
    facts = {p.stem: check_c3d_structure(p) for p in sorted(vendor_c3d_dir.glob("*.c3d"))}
    assert facts["Vicon"].analog_channels == 38 and facts["Vicon"].analog_per_frame == 760
    assert facts["Qualisys"].analog_channels == 69 and facts["Qualisys"].rate_hz == 200.0
    assert facts["Optotrak"].n_frames == 1149 and facts["Optotrak"].available_frames == 29
