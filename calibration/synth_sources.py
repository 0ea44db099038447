"""The synthetic talker's sources: what each facial action moves, and how far.

A *source* is one physiologically motivated action (a muscle or a synergy)
with a spatial field over the skin. Thirteen of them are linear: a direction
per marker (toward the muscle's bony origin, or a fixed rule such as
protrusion or lid closure) times a compactly supported Wendland falloff
``(1 - r/R)^4 (4 r/R + 1)`` of the distance from the source's centre, masked to
one side of the lip line. The jaw is the fourteenth and is not a field: each
lower-face marker turns about the condyle axis by its own share of the jaw
angle (:func:`jaw_source` computes those shares).

This module holds :class:`Source`, the table of field sources and the two
builders :func:`jaw_source` and :func:`field_sources` that
:func:`facestream.calibration.synth_anatomy.make_talker` calls, in that order,
with the talker's generator. ``docs/synthetic-talker.md`` describes the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "CONDYLE_YZ_MM",
    "JAW_CARRY_SPAN_MM",
    "JAW_CARRY_TOP_Y_MM",
    "JAW_CHIN_ATTENUATION",
    "JAW_LATERAL_ATTENUATION",
    "LOWER_LIP_Y_MM",
    "SOURCE_NAMES",
    "TISSUE_LAG_HZ",
    "TISSUE_LAG_RIM",
    "Source",
    "field_sources",
    "jaw_source",
]

# Soft-tissue transmission: low-pass corner of the lagged share, Hz, and the
# lag share at the rim of a field (it grows linearly with distance).
TISSUE_LAG_HZ = 4.0
TISSUE_LAG_RIM = 0.9

# Condyle axis: parallel to x through (y, z) = (-20, 20) mm in head coordinates.
CONDYLE_YZ_MM = (-20.0, 20.0)
# Jaw carriage of the skin: the share of the mandible's rotation rises from
# 0 at this height (just above the lip line) to 1 at the lower lip, over
# JAW_CARRY_SPAN_MM; below the lower lip the soft tissue over the chin loses up
# to JAW_CHIN_ATTENUATION of it (reached 36 mm below the lip, at the chin), and
# lateral cheek/masseter tissue up to JAW_LATERAL_ATTENUATION.
JAW_CARRY_TOP_Y_MM = -58.0
JAW_CARRY_SPAN_MM = 10.0
LOWER_LIP_Y_MM = -68.0
JAW_CHIN_ATTENUATION = 0.25
JAW_LATERAL_ATTENUATION = 0.4


@dataclass(frozen=True, eq=False)
class Source:
    """One facial action and its spatial field.

    Parameters
    ----------
    name : str
    kind : str
        ``"field"`` (displacement = activation × ``field_mm``) or
        ``"rotation"`` (the jaw: activation is an angle in degrees, each
        marker rotates about the condyle axis by ``weights[m]`` × angle).
    side : str
        ``"upper"``, ``"lower"`` or ``"both"``: which side of the lip line
        the field may touch.
    description : str
    weights : ndarray, shape (n_markers,)
        Spatial falloff in [0, 1] after masking.
    field_mm : ndarray, shape (n_markers, 3)
        Displacement per unit activation, mm. For the jaw: the displacement
        of a 1-degree rotation (its linearisation, for reference only).
    lag : ndarray, shape (n_markers,)
        Tissue lag share in [0, 1): a marker far from the source centre
        follows a low-passed activation ``(1 - lag) a + lag · lowpass(a)``,
        because soft tissue transmits the pull with some delay.
    """

    name: str
    kind: str
    side: str
    description: str
    weights: NDArray[np.float64]
    field_mm: NDArray[np.float64]
    lag: NDArray[np.float64]


def _wendland(r_mm: NDArray[np.float64], radius_mm: float) -> NDArray[np.float64]:
    q = np.clip(r_mm / radius_mm, 0.0, 1.0)
    out: NDArray[np.float64] = (1.0 - q) ** 4 * (4.0 * q + 1.0)
    return out


def _unit_rows(v: NDArray[np.float64]) -> NDArray[np.float64]:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    out: NDArray[np.float64] = v / np.where(norm > 0, norm, 1.0)
    return out


# name, side, description, centre (x, y, z) mm, radius mm, gain mm, direction rule
_FIELD_SPECS: tuple[tuple[str, str, str, tuple[float, float, float], float, float, str], ...] = (
    (
        "lip_protrusion",
        "both",
        "orbicularis oris: rounding and protrusion of both lips",
        (0.0, -62.0, 101.0),
        68.0,
        7.0,
        "protrude",
    ),
    (
        "spread_left",
        "both",
        "risorius/zygomaticus: left lip corner pulled out and back",
        (25.0, -62.0, 95.0),
        52.0,
        7.0,
        "spread+",
    ),
    (
        "spread_right",
        "both",
        "risorius/zygomaticus: right lip corner pulled out and back",
        (-25.0, -62.0, 95.0),
        52.0,
        7.0,
        "spread-",
    ),
    (
        "upper_lip_raise",
        "upper",
        "levator labii superioris: upper lip raised",
        (0.0, -54.0, 103.0),
        48.0,
        5.0,
        "up",
    ),
    (
        "lower_lip_depress",
        "lower",
        "depressor labii inferioris: lower lip lowered and everted",
        (0.0, -70.0, 101.0),
        48.0,
        4.5,
        "down",
    ),
    (
        "mentalis",
        "lower",
        "mentalis: chin boss raised, lower lip pushed up",
        (0.0, -92.0, 92.0),
        48.0,
        5.0,
        "chin",
    ),
    (
        "blink_left",
        "upper",
        "orbicularis oculi (palpebral): left upper lid closes",
        (32.0, 8.0, 90.0),
        22.0,
        9.0,
        "lid",
    ),
    (
        "blink_right",
        "upper",
        "orbicularis oculi (palpebral): right upper lid closes",
        (-32.0, 8.0, 90.0),
        22.0,
        9.0,
        "lid",
    ),
    (
        "brow_left",
        "upper",
        "frontalis (lateral part): left brow raised",
        (31.0, 24.0, 86.0),
        60.0,
        6.0,
        "brow",
    ),
    (
        "brow_right",
        "upper",
        "frontalis (lateral part): right brow raised",
        (-31.0, 24.0, 86.0),
        60.0,
        6.0,
        "brow",
    ),
    (
        "cheek_left",
        "upper",
        "zygomaticus major / orbicularis oculi: left cheek raised",
        (42.0, -38.0, 86.0),
        56.0,
        6.0,
        "cheek+",
    ),
    (
        "cheek_right",
        "upper",
        "zygomaticus major / orbicularis oculi: right cheek raised",
        (-42.0, -38.0, 86.0),
        56.0,
        6.0,
        "cheek-",
    ),
    (
        "cheek_puff",
        "both",
        "intraoral pressure (stops) and buccinator: both cheeks bulge out",
        (50.0, -58.0, 82.0),
        80.0,
        5.0,
        "puff",
    ),
)
# Sources whose field is mirrored to the other side of the face (x -> -x).
_BILATERAL = frozenset({"cheek_puff"})
SOURCE_NAMES = ("jaw",) + tuple(s[0] for s in _FIELD_SPECS)


# Bony origins (head coordinates, mm) toward which a contracting muscle
# draws the skin of its field.
_ORIGINS_MM: dict[str, tuple[float, float, float]] = {
    "spread+": (70.0, -45.0, 55.0),  # left risorius / zygomaticus: toward the masseter fascia
    "spread-": (-70.0, -45.0, 55.0),
    "up": (0.0, -5.0, 95.0),  # levator labii: infraorbital margin (midline lumped)
    "down": (0.0, -110.0, 85.0),  # depressor labii: mandible below the lip
    "chin": (0.0, -70.0, 80.0),  # mentalis: incisive fossa, up and in
    "cheek+": (70.0, -5.0, 55.0),  # zygomaticus major: zygomatic bone
    "cheek-": (-70.0, -5.0, 55.0),
}


def _directions(
    rule: str, rest: NDArray[np.float64], centre: NDArray[np.float64]
) -> NDArray[np.float64]:
    n = len(rest)
    x = rest[:, 0]
    if rule == "protrude":
        # Forward, and toward the mouth centre laterally (rounding narrows).
        d = np.stack(
            [-0.6 * np.clip((x - centre[0]) / 25.0, -1, 1), np.zeros(n), np.ones(n)], axis=1
        )
    elif rule in _ORIGINS_MM:
        # A muscle pulls the skin toward its bony origin, so the directions
        # fan out over the field instead of being parallel.
        d = np.asarray(_ORIGINS_MM[rule]) - rest
    elif rule == "puff":
        d = np.stack([np.sign(x) * 0.8, np.zeros(n), np.full(n, 0.5)], axis=1)
    elif rule == "lid":
        d = np.tile([0.0, -1.0, 0.15], (n, 1))
    elif rule == "brow":
        d = np.tile([0.0, 1.0, 0.15], (n, 1))
    else:  # pragma: no cover - the table above is closed
        raise ValueError(rule)
    return _unit_rows(d.astype(np.float64))


def jaw_source(
    rng: np.random.Generator,
    base_mm: NDArray[np.float64],
    rest_mm: NDArray[np.float64],
    lower: NDArray[np.bool_],
    movable: NDArray[np.bool_],
) -> Source:
    """The jaw: how much of the mandible's rotation each skin marker follows.

    Parameters
    ----------
    rng : numpy.random.Generator
        The talker's generator; one draw (the overall carriage gain).
    base_mm : ndarray, shape (n_markers, 3)
        Layout rest positions, head coordinates, mm.
    rest_mm : ndarray, shape (n_markers, 3)
        The talker's perturbed rest pose, mm (the lever arms of the rotation).
    lower, movable : ndarray of bool, shape (n_markers,)
        Markers on or below the lip line; markers that are not head-fixed.

    Returns
    -------
    Source
        Kind ``"rotation"``; ``field_mm`` is the displacement of 1 degree.
    """
    n = len(base_mm)
    y = base_mm[:, 1]
    # The lower lip sits on the lower incisors and rides the jaw almost
    # fully; the share rises over the 10 mm from just above the lip line to
    # the lower lip, so the shared corners follow about a third of it. Below
    # the lip the skin over the mentum and the jaw line slides over the bone
    # (soft tissue attenuates), and laterally the cheek and masseter tissue is
    # only partly carried, so chin and jaw-line markers move less than the
    # lower lip, as in real speech.
    q = np.clip((JAW_CARRY_TOP_Y_MM - y) / JAW_CARRY_SPAN_MM, 0.0, 1.0)
    carry = q * q * (3.0 - 2.0 * q)
    below_lip = np.clip((LOWER_LIP_Y_MM - y) / 36.0, 0.0, 1.0)
    lateral = np.clip((np.abs(base_mm[:, 0]) - 20.0) / 35.0, 0.0, 1.0)
    lateral = lateral * lateral * (3.0 - 2.0 * lateral)
    transmit = (1.0 - JAW_CHIN_ATTENUATION * below_lip) * (1.0 - JAW_LATERAL_ATTENUATION * lateral)
    jaw_w = carry * transmit * lower * movable
    jaw_w = jaw_w * rng.uniform(0.95, 1.05)
    dy = rest_mm[:, 1] - CONDYLE_YZ_MM[0]
    dz = rest_mm[:, 2] - CONDYLE_YZ_MM[1]
    one_deg = np.deg2rad(1.0) * jaw_w
    jaw_field = np.stack([np.zeros(n), -dz * one_deg, dy * one_deg], axis=1)
    return Source(
        "jaw",
        "rotation",
        "lower",
        "mandible: opening rotation about the condyle axis",
        jaw_w.astype(np.float64),
        jaw_field,
        np.zeros(n),
    )


def field_sources(
    rng: np.random.Generator,
    base_mm: NDArray[np.float64],
    upper: NDArray[np.bool_],
    lower: NDArray[np.bool_],
    movable: NDArray[np.bool_],
) -> list[Source]:
    """The linear sources of the table, in table order.

    Parameters
    ----------
    rng : numpy.random.Generator
        The talker's generator; per source, the centre jitter (1.5 mm) and
        the gain (±10 %).
    base_mm : ndarray, shape (n_markers, 3)
        Layout rest positions, head coordinates, mm.
    upper, lower, movable : ndarray of bool, shape (n_markers,)
        Markers on or above / on or below the lip line; not head-fixed.

    Returns
    -------
    list of Source
        Kind ``"field"``, one per row of the table.
    """
    sources: list[Source] = []
    for name, side, desc, centre, radius, gain, rule in _FIELD_SPECS:
        c = np.asarray(centre) + rng.normal(0.0, 1.5, size=3)
        dist = np.linalg.norm(base_mm - c, axis=1)
        if name in _BILATERAL:
            dist = np.minimum(dist, np.linalg.norm(base_mm - c * [-1.0, 1.0, 1.0], axis=1))
        w = _wendland(dist, radius)
        mask = movable & (upper if side == "upper" else lower if side == "lower" else True)
        w = w * mask
        g = gain * rng.uniform(0.9, 1.1)
        f = _directions(rule, base_mm, c) * (g * w)[:, None]
        lag = TISSUE_LAG_RIM * np.sqrt(np.clip(dist / radius, 0.0, 1.0)) * (w > 0)
        sources.append(
            Source(name, "field", side, desc, w.astype(np.float64), f.astype(np.float64), lag)
        )
    return sources
