"""facestream: real-time facial motion capture from a few markers.

The installed packages are ``facestream.protocol`` (wire formats, sans-IO),
``facestream.calibration`` (the offline model fit), ``facestream.service``
(the asyncio server and the command line) and ``facestream.renderer``
(offscreen drawing). This module holds the small public API a lab needs to
use a fitted model from its own Python script, without the server::

    import numpy as np
    import facestream

    model = facestream.load_model("out/model.npz")
    disp_selected_mm = np.zeros((1, model.k, 3))   # one frame: k markers' displacements
    disp_all_mm = model.reconstruct(disp_selected_mm)  # (1, 57, 3): every marker's
    positions_mm = model.rest_positions_mm + disp_all_mm

It must never import the service or the renderer: importing ``facestream``
costs numpy and the model file's reader only.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from facestream.calibration.model_file import ModelFileError, RegionModelFile, load_model

__all__ = ["ModelFileError", "RegionModelFile", "__version__", "load_model"]

_FROM_MODEL_FILE = ("ModelFileError", "RegionModelFile", "load_model")


def __getattr__(name: str) -> Any:
    # Resolved on first use (PEP 562): every "import facestream.protocol"
    # imports this module first, and protocol/ must load no IO module, not
    # even importlib.metadata's threading.
    if name in _FROM_MODEL_FILE:
        from facestream.calibration import model_file

        return getattr(model_file, name)
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("facestream")
        except PackageNotFoundError:  # a source tree that is not installed
            return "0+unknown"
    raise AttributeError(f"module 'facestream' has no attribute {name!r}")
