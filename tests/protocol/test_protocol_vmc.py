"""VMC and /face/blend bytes: the spec's vectors, python-osc's reading, the 1500-byte limit."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.rig import ARKIT_NAMES
from facestream.protocol.errors import LocalProtocolError
from facestream.protocol.vmc import BlendOscEncoder, VmcBlendEncoder
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage

SPEC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
_BLOCK = re.compile(r"^```vmc-vector\n(.*?)^```", re.S | re.M)


def _vectors() -> dict[str, dict[str, str]]:
    out = {}
    for body in _BLOCK.findall(SPEC.read_text(encoding="utf-8")):
        vec = {}
        for line in body.strip().splitlines():
            key, _, value = line.partition(":")
            vec[key.strip()] = value.strip()
        out[vec["name"]] = vec
    return out


def _hex(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


def test_vmc_vector_of_the_spec() -> None:
    vec = _vectors()["two_shapes_held"]
    enc = VmcBlendEncoder(vec["names"].split())
    weights = [[float(x) for x in vec["weights"].split()]]
    ((bundle,),) = enc.encode_batch(
        weights, times_s=[float(vec["time_s"])], timetags_s=[float(vec["timetag_unix_s"])],
        tracking=[vec["tracking"] == "1"],
    )
    assert bundle == _hex(vec["bundle"])
    msgs = [(m.address, m.params) for m in OscBundle(bundle)]
    assert msgs == [
        ("/VMC/Ext/OK", [1, 3, 0, 0]),
        ("/VMC/Ext/T", [1.5]),
        ("/VMC/Ext/Blend/Val", ["jawOpen", 0.5]),
        ("/VMC/Ext/Blend/Val", ["eyeBlinkLeft", 0.25]),
        ("/VMC/Ext/Blend/Apply", []),
    ]


def test_blend_vector_of_the_spec() -> None:
    vec = _vectors()["blend_two_shapes"]
    enc = BlendOscEncoder(vec["names"].split())
    weights = [[float(x) for x in vec["weights"].split()]]
    (bundle,) = enc.encode_batch(weights, timetags_s=[float(vec["timetag_unix_s"])])
    assert bundle == _hex(vec["bundle"])
    assert enc.names_message == _hex(vec["names_message"])
    assert OscMessage(enc.names_message).params == ["jawOpen", "eyeBlinkLeft"]
    msg = OscBundle(bundle).content(0)
    assert (msg.address, msg.params) == ("/face/blend", [0.5, 0.25])


def test_52_shapes_split_into_bundles_within_1500_bytes_with_apply_last() -> None:
    enc = VmcBlendEncoder(ARKIT_NAMES)
    rng = np.random.default_rng(3)
    weights = rng.random((3, 52))
    frames = enc.encode_batch(weights, times_s=[0.0, 0.1, 0.2], timetags_s=[1e9] * 3)
    for i, bundles in enumerate(frames):
        assert len(bundles) == 2 and all(len(b) <= 1500 for b in bundles)
        msgs = [m for b in bundles for m in OscBundle(b)]
        assert [m.address for m in msgs[:2]] == ["/VMC/Ext/OK", "/VMC/Ext/T"]
        assert msgs[-1].address == "/VMC/Ext/Blend/Apply"
        vals = msgs[2:-1]
        assert [m.params[0] for m in vals] == list(ARKIT_NAMES)
        np.testing.assert_allclose([m.params[1] for m in vals], weights[i], atol=1e-7)


def test_encoders_refuse_bad_input() -> None:
    with pytest.raises(LocalProtocolError, match="distinct"):
        VmcBlendEncoder(["a", "a"])
    with pytest.raises(LocalProtocolError, match="printable ASCII"):
        BlendOscEncoder(["mouth\u00e9"])
    with pytest.raises(LocalProtocolError, match="too small"):
        VmcBlendEncoder(ARKIT_NAMES, max_datagram_bytes=64)
    enc = VmcBlendEncoder(["a", "b"])
    with pytest.raises(LocalProtocolError, match=r"shape \(1, 2\)"):
        enc.encode_batch([[0.1]], times_s=[0.0], timetags_s=[0.0])
    with pytest.raises(LocalProtocolError, match="NaN or infinity"):
        enc.encode_batch([[0.1, np.nan]], times_s=[0.0], timetags_s=[0.0])
