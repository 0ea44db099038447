"""The default ARKit-52 rig of the face57 layout, authored from the synthetic talker.

Every shape is built from the geometry and the motion sources of the
synthetic talker (:mod:`facestream.calibration.synth_anatomy`, seed 0): its
sources' full-activation displacements (the jaw's turn of 4 degrees about the
condyle axis scaled to 20, each field source at activation 1), their spatial falloffs
(``Source.weights``), the muscles' bony origins and the lip line. Where a
source has no left/right split the shape takes it through a smooth side mask
(the performer's left is +x, the layout's ``_L`` markers). ``docs/rig.md``
lists how each shape is defined; the table :data:`_RECIPES` below is that
list in code.

Shapes are kept linearly independent (a test checks the conditioning), so a
frame's weights are identifiable from the 51 moving markers.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from facestream.calibration.layout import Layout, default_layout
from facestream.calibration.rig import ARKIT_ANTAGONISTS, ARKIT_NAMES, UNSEEN_NAMES, Rig
from facestream.calibration.synth_anatomy import LIP_LINE_Y_MM, Talker, make_talker
from numpy.typing import NDArray

__all__ = ["JAW_LINEAR_DEG", "JAW_OPEN_DEG", "default_rig"]

FloatArray = NDArray[np.float64]

JAW_OPEN_DEG = 20.0
"""jawOpen = 1 is the jaw turned this far about the condyle axis."""
JAW_LINEAR_DEG = 4.0
"""The jaw's turn the jawOpen field is taken at, then scaled to JAW_OPEN_DEG.

A rotation is not linear in its angle: the 20-degree chord points further
back than the small turns of speech (the talker's jaw turns 0 to 8 degrees,
p95 3.9), and a solve on it added jawForward to bring the chin forward again
(mean 0.16 over ten of the talker's sentences). Taken at 4 degrees the field
is right in the speech range (jawForward's mean 0.04, jawOpen's error
against the true turn 0.006 instead of 0.015); a wide open jaw reads
slightly off instead."""

_JAW_SCALE = JAW_OPEN_DEG / JAW_LINEAR_DEG


class _Parts:
    """What the recipes draw on: the talker's fields, falloffs, side masks."""

    def __init__(self, talker: Talker) -> None:
        self.talker = talker
        self.rest = talker.layout.rest_positions_mm
        x = self.rest[:, 0]
        # Smooth side masks: 0.5 at the midline, full 10 mm off it.
        self.left = np.clip(0.5 + x / 20.0, 0.0, 1.0)
        self.right = 1.0 - self.left
        self.movable = ~talker.head_fixed
        self.lips = np.array([r == "mouth" for r in talker.layout.regions], dtype=np.float64)
        self.upper = talker.upper_mask.astype(np.float64)
        self.lower = talker.lower_mask.astype(np.float64)

    def full(self, name: str, amount: float = 1.0) -> FloatArray:
        """The talker's displacement (n, 3), mm, with one source at ``amount``."""
        act = np.zeros((1, len(self.talker.sources)))
        act[0, self.talker.source_names.index(name)] = amount
        return np.asarray(self.talker.displacements_mm(act)[0])

    def falloff(self, name: str) -> FloatArray:
        return np.asarray(self.talker.source(name).weights, dtype=np.float64)

    def toward(self, origin: tuple[float, float, float]) -> FloatArray:
        """Unit directions (n, 3) from each marker toward a point, mm."""
        d = np.asarray(origin, dtype=np.float64) - self.rest
        return np.asarray(d / np.linalg.norm(d, axis=1, keepdims=True))

    def bump(self, centre: tuple[float, float, float], radius_mm: float) -> FloatArray:
        """A Gaussian falloff (n,) about a point, zero on head-fixed markers."""
        r = np.linalg.norm(self.rest - np.asarray(centre), axis=1)
        return np.asarray(np.exp(-((r / radius_mm) ** 2)) * self.movable)


def _v(
    p: _Parts, w: FloatArray, direction: FloatArray | tuple[float, ...], mm: float
) -> FloatArray:
    """A field (n, 3) of ``mm`` times falloff ``w`` (n,) along unit ``direction``."""
    d = np.asarray(direction, dtype=np.float64)
    if d.ndim == 1:
        d = np.broadcast_to(d / np.linalg.norm(d), p.rest.shape)
    return np.asarray(mm * w[:, None] * d)


def _sided(name: str, build: Callable[[_Parts, int], FloatArray]) -> dict[str, Recipe]:
    """``nameLeft`` (sign +1, +x side) and ``nameRight`` (sign -1) of one recipe."""
    return {f"{name}Left": lambda p: build(p, 1), f"{name}Right": lambda p: build(p, -1)}


Recipe = Callable[[_Parts], FloatArray]


def _side(p: _Parts, sign: int) -> FloatArray:
    return p.left if sign > 0 else p.right


def _src(base: str, sign: int) -> str:
    return f"{base}_{'left' if sign > 0 else 'right'}"


_ZYGOMATIC = 70.0, -5.0, 55.0  # zygomatic bone (the talker's cheek origin)
_DAO = 55.0, -110.0, 70.0  # depressor anguli oris: the mandible's lower border


def _mirror(point: tuple[float, float, float], sign: int) -> tuple[float, float, float]:
    return sign * point[0], point[1], point[2]


def _press_directions(p: _Parts) -> FloatArray:
    """Toward the lip line (upper lip down, lower lip up) and back, unit rows."""
    n = len(p.rest)
    d = np.stack([np.zeros(n), np.sign(LIP_LINE_Y_MM - p.rest[:, 1]), np.full(n, -0.5)], axis=1)
    return np.asarray(d / np.sqrt(1.25))


_RECIPES: dict[str, Recipe] = {
    # Eyes: one lid marker and two orbit markers per eye.
    **_sided("eyeBlink", lambda p, s: p.full(_src("blink", s))),
    **_sided("eyeWide", lambda p, s: -0.6 * p.full(_src("blink", s))
             + 0.15 * p.full(_src("brow", s)) * _side(p, s)[:, None]),
    **_sided("eyeSquint", lambda p, s: 0.2 * p.full(_src("blink", s))
             + _v(p, p.bump((s * 40.0, -12.0, 88.0), 16.0), (0, 1, 0.2), 3.0)),
    # Jaw: the mandible's rotation, and its forward and sideways slides.
    "jawOpen": lambda p: _JAW_SCALE * p.full("jaw", JAW_LINEAR_DEG),
    "jawForward": lambda p: _v(p, p.falloff("jaw"), (0, 0, 1), 4.0),
    **_sided("jaw", lambda p, s: _v(p, p.falloff("jaw"), (s, 0, 0), 5.0)),
    # Mouth, both sides.
    "mouthClose": lambda p: -0.5 * _JAW_SCALE * p.full("jaw", JAW_LINEAR_DEG) * p.lips[:, None],
    "mouthFunnel": lambda p: p.full("lip_protrusion")
    + 0.4 * (p.full("upper_lip_raise") + p.full("lower_lip_depress")) * p.lips[:, None],
    "mouthPucker": lambda p: 0.8 * p.full("lip_protrusion")
    + _v(p, p.lips * np.clip(p.rest[:, 0] / 25.0, -1, 1), (-1, 0, 0), 4.0),
    **_sided("mouth", lambda p, s: _v(p, p.falloff("lip_protrusion"), (s, 0, 0), 4.0)),
    "mouthRollLower": lambda p: _v(p, p.lips * p.lower, (0, 1, -1), 3.0),
    "mouthRollUpper": lambda p: _v(p, p.lips * p.upper, (0, -1, -1), 3.0),
    "mouthShrugLower": lambda p: p.full("mentalis"),
    "mouthShrugUpper": lambda p: _v(p, p.falloff("upper_lip_raise"), (0, 0.5, 1), 3.0),
    # Mouth, one side each.
    **_sided("mouthSmile", lambda p, s: _v(
        p, p.falloff(_src("spread", s)), p.toward(_mirror(_ZYGOMATIC, s)), 7.0)),
    **_sided("mouthFrown", lambda p, s: _v(
        p, p.falloff(_src("spread", s)), p.toward(_mirror(_DAO, s)), 5.0)),
    **_sided("mouthDimple", lambda p, s: _v(
        p, p.falloff(_src("spread", s)) ** 2, (s * 0.3, 0, -1), 4.0)),
    **_sided("mouthStretch", lambda p, s: p.full(_src("spread", s))),
    **_sided("mouthPress", lambda p, s: _v(p, p.lips * _side(p, s), _press_directions(p), 2.0)),
    **_sided("mouthLowerDown", lambda p, s: p.full("lower_lip_depress") * _side(p, s)[:, None]),
    **_sided("mouthUpperUp", lambda p, s: p.full("upper_lip_raise") * _side(p, s)[:, None]),
    # Brows.
    **_sided("browDown", lambda p, s: _v(
        p, p.falloff(_src("brow", s)) * _side(p, s), (-s * 0.5, -1, 0), 4.0)),
    "browInnerUp": lambda p: _v(p, p.bump((0.0, 24.0, 92.0), 22.0), (0, 1, 0.15), 5.0),
    **_sided("browOuterUp", lambda p, s: p.full(_src("brow", s))
             * np.clip((s * p.rest[:, 0] - 10.0) / 35.0, 0.0, 1.0)[:, None]),
    # Cheeks and nose.
    "cheekPuff": lambda p: p.full("cheek_puff"),
    **_sided("cheekSquint", lambda p, s: p.full(_src("cheek", s))),
    **_sided("noseSneer", lambda p, s: _v(
        p, p.bump((s * 15.0, -38.0, 99.0), 14.0), (0, 1, 0.3), 3.0)),
}  # fmt: skip


def default_rig(layout: Layout | None = None, *, regularization_mm2: float = 0.01) -> Rig:
    """The default ARKit-52 rig, authored from the synthetic talker (seed 0).

    Parameters
    ----------
    layout : Layout, optional
        Default face57. Another facial layout in the same head frame gets
        the same recipes evaluated on its markers.
    regularization_mm2 : float
        Ridge of the solve, mm^2.

    Returns
    -------
    Rig
        52 shapes in :data:`~facestream.calibration.rig.ARKIT_NAMES` order;
        the gaze and tongue shapes have zero fields.
    """
    layout = layout or default_layout()
    parts = _Parts(make_talker(layout, seed=0))
    n = layout.n_markers
    fields = np.zeros((len(ARKIT_NAMES), n, 3))
    for i, name in enumerate(ARKIT_NAMES):
        if name not in UNSEEN_NAMES:
            fields[i] = _RECIPES[name](parts) * parts.movable[:, None]
    return Rig(
        names=ARKIT_NAMES,
        displacements_mm=fields,
        rest_positions_mm=np.array(layout.rest_positions_mm, dtype=np.float64),
        marker_names=layout.names,
        layout_name=layout.name,
        regularization_mm2=regularization_mm2,
        description={
            "source": "facestream default rig: synthetic talker seed 0 (docs/rig.md)",
            "unseen": sorted(UNSEEN_NAMES),
        },
        antagonists=ARKIT_ANTAGONISTS,
    )
