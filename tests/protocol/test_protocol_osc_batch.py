"""OscFrameEncoder.encode_batch gives, frame by frame, the bytes of encode()."""

from __future__ import annotations

import numpy as np
import pytest
from facestream.protocol.errors import LocalProtocolError
from facestream.protocol.osc import OscFrameEncoder, OscOutputLayout
from hypothesis import given, settings
from hypothesis import strategies as st
from pythonosc.osc_bundle import OscBundle

NAMES = [f"M{i:02d}" for i in range(57)]
K = 10
T0 = 1_700_000_000.25

LAYOUTS = {
    "compact": OscOutputLayout(),
    "compact-regions": OscOutputLayout(regions=True),
    "compact-no-bundle": OscOutputLayout(bundle=False),
    "compact-no-bundle-regions": OscOutputLayout(bundle=False, regions=True),
    "compact-bare": OscOutputLayout(frame=False, features=False, head=False),
    "per-marker": OscOutputLayout.per_marker(),  # several bundles: frame by frame
    "per-marker-no-bundle": OscOutputLayout.per_marker(bundle=False),
    "features": OscOutputLayout.features_only(),
    "features-no-bundle-prefix": OscOutputLayout.features_only(bundle=False, prefix="/s2"),
    "small-datagrams": OscOutputLayout(max_datagram_bytes=600),  # chunked markers
}


def _batch(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    pos = rng.normal(0, 40, size=(n, len(NAMES), 3))
    pos[rng.random((n, len(NAMES))) < 0.05] = np.nan
    return {
        "frame_numbers": (np.arange(n, dtype=np.int64) + 2**32 - n // 2) % 2**32,
        "positions_mm": pos,
        "timetags_s": T0 + np.arange(n) * 0.0083333 + rng.random(n) * 1e-4,
        "flags": rng.integers(0, 16, n),
        "features_mm": rng.normal(0, 10, size=(n, 4)),
        "head_poses": rng.normal(0, 1, size=(n, 7)),
        "head_valid": rng.random(n) < 0.6,
        "regions_mm": rng.normal(0, 3, size=(n, K, 3)),
    }


def _in_one_batch(enc: OscFrameEncoder, b: dict) -> list[list[bytes]]:
    return enc.encode_batch(
        b["frame_numbers"],
        b["positions_mm"],
        timetags_s=b["timetags_s"],
        flags=b["flags"],
        features_mm=b["features_mm"],
        head_poses=b["head_poses"],
        head_valid=b["head_valid"],
        regions_mm=b["regions_mm"],
    )


def _one_by_one(enc: OscFrameEncoder, b: dict, *, head: bool = True, features: bool = True,
                regions: bool = True) -> list[list[bytes]]:
    n = b["frame_numbers"].shape[0]
    return [
        enc.encode(
            int(b["frame_numbers"][i]),
            b["positions_mm"][i],
            timetag=float(b["timetags_s"][i]),
            flags=int(b["flags"][i]),
            features_mm=b["features_mm"][i] if features else None,
            head_pose=b["head_poses"][i] if head and b["head_valid"][i] else None,
            regions_mm=b["regions_mm"][i] if regions else None,
        )
        for i in range(n)
    ]


@pytest.mark.parametrize("n", [0, 1, 7, 8, 40])
@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_batch_equals_frame_by_frame(name: str, n: int) -> None:
    enc = OscFrameEncoder(LAYOUTS[name], NAMES, n_regions=K)
    b = _batch(n)
    assert _in_one_batch(enc, b) == _one_by_one(enc, b)


@pytest.mark.parametrize("name", ["compact", "compact-no-bundle-regions", "features"])
@pytest.mark.parametrize(("head", "features", "regions"), [(False, False, False),
                                                           (True, True, False),
                                                           (False, True, True)])
def test_optional_messages_left_out(name: str, head: bool, features: bool, regions: bool) -> None:
    enc = OscFrameEncoder(LAYOUTS[name], NAMES, n_regions=K)
    b = _batch(20, seed=1)
    got = enc.encode_batch(
        b["frame_numbers"],
        b["positions_mm"],
        timetags_s=b["timetags_s"],
        flags=b["flags"],
        features_mm=b["features_mm"] if features else None,
        head_poses=b["head_poses"] if head else None,
        regions_mm=b["regions_mm"] if regions else None,
    )
    b["head_valid"][:] = True  # head_valid None: every given pose is sent
    assert got == _one_by_one(enc, b, head=head, features=features, regions=regions)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 30), st.integers(0, 2**32 - 1), st.sampled_from(sorted(LAYOUTS)))
def test_random_batches_equal_frame_by_frame(n: int, seed: int, name: str) -> None:
    enc = OscFrameEncoder(LAYOUTS[name], NAMES, n_regions=K)
    b = _batch(n, seed)
    assert _in_one_batch(enc, b) == _one_by_one(enc, b)


def test_every_flag_bit_goes_on_the_wire() -> None:
    # The frame state (facestream.protocol.frame_flags) is the caller's to
    # compose; the encoder sends it whole, so a held frame never looks live.
    enc = OscFrameEncoder(OscOutputLayout(), NAMES)
    b = _batch(12)
    flags = np.array([0, 1, 2, 3, 4, 5, 6, 7, 12, 13, 2**30, 2**30 + 1])
    got = enc.encode_batch(b["frame_numbers"], b["positions_mm"], timetags_s=b["timetags_s"],
                           flags=flags)
    sent = [list(OscBundle(d[0]))[0].params[1] for d in got]
    assert sent == [int(f) for f in flags]
    (single,) = enc.encode(5, b["positions_mm"][0], timetag=T0, flags=6)
    assert list(OscBundle(single))[0].params == [5, 6]


def test_batch_checks_its_inputs() -> None:
    enc = OscFrameEncoder(OscOutputLayout(), NAMES)
    b = _batch(10)
    args = (b["frame_numbers"], b["positions_mm"])
    kw = {"timetags_s": b["timetags_s"], "flags": b["flags"]}
    with pytest.raises(LocalProtocolError, match=r"positions_mm has shape \(10, 56, 3\)"):
        enc.encode_batch(args[0], b["positions_mm"][:, :56], **kw)
    with pytest.raises(LocalProtocolError, match=r"timetags_s has shape \(9,\), expected \(10,\)"):
        enc.encode_batch(*args, timetags_s=b["timetags_s"][:9], flags=b["flags"])
    with pytest.raises(LocalProtocolError, match="frame_numbers must be int64"):
        enc.encode_batch(args[0] + 0.5, args[1], **kw)
    for n in (3, 10):  # frame by frame and as records: the same errors
        bad = b["frame_numbers"][:n].copy()
        bad[1] = 2**32
        with pytest.raises(LocalProtocolError, match="frame_number 4294967296 is outside u32"):
            enc.encode_batch(bad, b["positions_mm"][:n], timetags_s=b["timetags_s"][:n],
                             flags=b["flags"][:n])
        flags = b["flags"][:n].copy()
        flags[0] = -1
        with pytest.raises(LocalProtocolError, match="flags -1 must be a non-negative int32"):
            enc.encode_batch(b["frame_numbers"][:n], b["positions_mm"][:n],
                             timetags_s=b["timetags_s"][:n], flags=flags)
    with pytest.raises(LocalProtocolError, match=r"head_poses has shape \(10, 6\)"):
        enc.encode_batch(*args, **kw, head_poses=b["head_poses"][:, :6])
    with pytest.raises(LocalProtocolError, match="no NTP timetag"):
        enc.encode_batch(*args, timetags_s=np.full(10, np.nan), flags=b["flags"])
