"""Offline stage: fit the independent-kinematic-region model and report it.

The method is Lucero & Munhall's: stack the displacement series of every
marker into A (3T x n), pick the k most linearly independent markers with
column-pivoted QR (or one of the comparison selectors), and write every marker
as a least-squares combination of those k. This package also holds the face
layout, the deterministic synthetic talker, the C3D/TRC loaders, the model
file and the dense-mesh weights.

It must never import ``service`` or ``renderer``. It imports nothing heavy at
package level: ``facestream.calibration.model_file`` and ``facestream.calibration.kabsch`` are
numpy-only so that the online service can load a model without scipy.
Import the submodules directly, e.g. ``from calibration.layout import
default_layout``.
"""

if not __name__.startswith("facestream."):
    # The folder sits at the top of the repository, but the package is
    # installed as facestream.calibration: a bare "import calibration" (from a source
    # checkout on sys.path) would load a second copy under a generic name.
    raise ImportError(f"import facestream.calibration, not {__name__}")
