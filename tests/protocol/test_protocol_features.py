"""Articulatory features: definitions on known geometry, names, NaN, batch form."""

from __future__ import annotations

import math

import numpy as np
import pytest
from facestream.protocol.errors import LocalProtocolError
from facestream.protocol.features import FEATURE_NAMES, FeatureExtractor

NAMES = ["FH", "NBR", "LIP_LC", "LIP_UC", "LIP_RC", "LIP_LCN", "CHIN_C"]
REST = np.array(
    [
        [0.0, 60.0, 84.0],
        [0.0, 2.0, 103.0],  # NBR
        [25.0, -62.0, 95.0],  # LIP_LC
        [0.0, -56.0, 103.0],  # LIP_UC
        [-25.0, -62.0, 95.0],  # LIP_RC
        [0.0, -68.0, 101.0],  # LIP_LCN
        [0.0, -104.0, 89.0],  # CHIN_C
    ]
)


def test_rest_pose() -> None:
    ex = FeatureExtractor(NAMES, REST)
    got = ex.compute(REST)
    assert FEATURE_NAMES == ("lip_aperture", "lip_width", "jaw_opening", "lip_protrusion")
    np.testing.assert_allclose(got, [math.hypot(12, 2), 50.0, 0.0, 0.0])


def test_opening_jaw_widening_and_protruding() -> None:
    ex = FeatureExtractor(NAMES, REST)
    pos = REST.copy()
    pos[6, 1] -= 10.0  # chin down 10 mm
    pos[5, 1] -= 6.0  # lower lip down 6 mm
    pos[2, 0] += 2.0  # left corner out 2 mm
    pos[[3, 5], 2] += [3.0, 1.0]  # lips forward 3 and 1 mm
    a, w, j, p = ex.compute(pos)
    assert a == pytest.approx(math.hypot(18, 4))  # 12 + 6 down, 2 + 3 - 1 forward
    assert w == pytest.approx(52.0)
    assert j == pytest.approx(math.hypot(116, 14) - math.hypot(106, 14))
    assert p == pytest.approx(2.0)


def test_out_argument_and_batch() -> None:
    ex = FeatureExtractor(NAMES, REST)
    frames = REST + np.random.default_rng(1).normal(size=(20, 7, 3))
    out = np.empty(4)
    assert ex.compute(frames[3], out=out) is out
    batch = ex.compute_many(frames)
    assert batch.shape == (20, 4)
    for t in range(20):
        np.testing.assert_allclose(batch[t], ex.compute(frames[t]), rtol=1e-12)


def test_nan_propagates_only_where_used() -> None:
    ex = FeatureExtractor(NAMES, REST)
    pos = REST.copy()
    pos[4] = np.nan  # LIP_RC: only lip width depends on it
    got = ex.compute(pos)
    assert math.isnan(got[1]) and not np.isnan(got[[0, 2, 3]]).any()


def test_missing_names_are_refused_at_construction() -> None:
    with pytest.raises(LocalProtocolError, match="lacks marker\\(s\\) NBR, CHIN_C"):
        FeatureExtractor(["LIP_UC", "LIP_LC", "LIP_LCN", "LIP_RC"], np.zeros((4, 3)))
    with pytest.raises(LocalProtocolError, match=r"shape \(6, 3\), expected \(7, 3\)"):
        FeatureExtractor(NAMES, REST[:6])
    bad = REST.copy()
    bad[1] = np.nan
    with pytest.raises(LocalProtocolError, match="must be finite"):
        FeatureExtractor(NAMES, bad)
    with pytest.raises(LocalProtocolError, match=r"expected \(n_frames, 7, 3\)"):
        FeatureExtractor(NAMES, REST).compute_many(REST)


def test_default_layout_ids() -> None:
    layout_mod = pytest.importorskip("facestream.calibration.layout")
    layout = layout_mod.default_layout()
    ex = FeatureExtractor.from_layout(layout)
    ids = [layout.ids[i] for i in ex.indices]
    assert ids == [36, 34, 12, 40, 38, 55]
    assert ex.compute(layout.rest_positions_mm)[2:] == pytest.approx([0.0, 0.0])
