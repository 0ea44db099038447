"""Fixtures for the service tests (helpers live in ``service_helpers.py``).

``service_helpers`` is imported by file location, not through ``sys.path``
order, so that it cannot be confused with another folder's module.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest


def _load_helpers():
    name = "service_helpers"
    if name in sys.modules:
        return sys.modules[name]
    path = Path(__file__).with_name("service_helpers.py")
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # test modules then import it by name
    spec.loader.exec_module(module)
    return module


_helpers = _load_helpers()
build_model = _helpers.build_model


@pytest.fixture
def model():
    return build_model()


@pytest.fixture
def model_path(tmp_path: Path, model) -> Path:
    p = tmp_path / "model.npz"
    from facestream.calibration.model_file import save_model

    save_model(p, model)
    return p
