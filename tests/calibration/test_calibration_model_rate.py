"""The model records its rate (calibrate --rate native|HZ); a newer format is refused clearly."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.model_file import FORMAT_VERSION, ModelFileError, load_model, save_model
from test_calibration_model_file import make_model


@pytest.mark.parametrize("rate_hz", [100.0, 200.0, 59.94])
def test_a_model_keeps_its_native_rate(tmp_path: Path, rate_hz: float) -> None:
    model = replace(make_model(), rate_hz=rate_hz, model_id="")
    save_model(tmp_path / "m.npz", model)
    loaded = load_model(tmp_path / "m.npz")
    assert loaded.rate_hz == rate_hz and loaded.model_id == model.model_id


def _with_version(path: Path, version: object) -> None:
    with np.load(path, allow_pickle=False) as z:
        data = {n: z[n] for n in z.files}
    meta = json.loads(str(data["metadata"][0]))
    meta["format_version"] = version
    data["metadata"] = np.array([json.dumps(meta)])
    np.savez(path, **data)


def test_a_newer_format_says_to_upgrade_and_an_unknown_one_to_recalibrate(tmp_path: Path) -> None:
    p = tmp_path / "model.npz"
    save_model(p, make_model())
    _with_version(p, FORMAT_VERSION + 1)
    with pytest.raises(
        ModelFileError,
        match=rf"unknown model format version {FORMAT_VERSION + 1}; this facestream reads "
        rf"version {FORMAT_VERSION}: the file was written by a newer facestream, so upgrade",
    ):
        load_model(p)
    _with_version(p, "one")
    with pytest.raises(ModelFileError, match=r"version 'one'; .* \(re-run 'facestream calibrate'"):
        load_model(p)
