"""Horn's eigenproblem for a single frame in scalar arithmetic (Theobald's QCP).

:func:`facestream.calibration.kabsch.solve_rigid` solves a stack of frames
with one stacked LAPACK ``eigh`` of Horn's 4 x 4 key matrices. For a stack of
one (a live frame), the LAPACK call and the dozen small array operations
around it cost about 20 µs, many times the arithmetic. This module evaluates
the same solution in Python floats:

* the key matrix ``K`` from the centred cross-covariance ``H`` (one pass over
  the points);
* its largest eigenvalue ``λ1`` by Newton's method on the characteristic
  polynomial ``λ⁴ + c2 λ² + c1 λ + c0`` (``K`` is traceless), started at the
  upper bound ``(|a|² + |b|²) / 2``, from where it converges monotonically
  (Theobald 2005);
* whether the second eigenvalue ``λ2`` lies below ``μ = λ1 (1 - g) / (1 + g)``,
  ``g`` = :data:`WIDE_GAP`, which is the gap test below, without computing
  ``λ2``: the deflated cubic ``q`` (roots ``λ2 ≥ λ3 ≥ λ4``, all real, ``K``
  being symmetric) has no root above ``μ`` exactly when ``q(μ)``, ``q'(μ)``
  and ``q''(μ)`` are all positive (Budan-Fourier: for a polynomial with real
  roots, the sign changes of its derivatives at ``μ`` count the roots above
  ``μ``). Three polynomial values, where Newton's method from ``λ1`` took a
  dozen steps;
* the eigenvector (the quaternion) as the largest column of ``adj(K - λ1 I)``.

It decides a frame only when the eigen-gap is wide. Near a double root,
polynomial roots are found only to about ``eps / gap`` relative, and the
adjugate's column to about ``eps / gap²``: at the degeneracy rule's
threshold (:data:`~facestream.calibration.kabsch.DEGENERATE_GAP_RTOL`,
``sqrt(eps)``) that is no digits at all. So when the relative gap
``(λ1 - λ2) / (λ1 + λ2)`` is below :data:`WIDE_GAP` (0.05: the rotation is
then good to about 1e-13, as from ``eigh``), :func:`solve_one` returns
``None`` and the caller solves the frame with ``eigh``. The degeneracy rule
therefore stays one rule, decided by ``eigh`` wherever it is anywhere near:
real head markers (forehead, temples and nose bridge: a gap of 0.3 to 1)
never get there, and near-collinear sets always do.

Python floats on purpose: its callers pass and receive them. The rotation of
the quaternion is :func:`facestream.calibration.horn_maps.rotation_of`, the
formula the stacks use too, evaluated here on floats.
"""

from __future__ import annotations

import math

from facestream.calibration.horn_maps import rotation_of

__all__ = ["WIDE_GAP", "solve_one"]

WIDE_GAP = 0.05
"""Relative eigen-gaps at or above this are solved here; below it, by ``eigh``."""

_NEWTON_STEPS = 60
_GAP_FACTOR = (1.0 - WIDE_GAP) / (1.0 + WIDE_GAP)


def _det3(
    a: float, b: float, c: float, d: float, e: float, f: float, g: float, h: float, i: float
) -> float:
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


Point = tuple[float, float, float]
Solution = tuple[
    tuple[float, ...],  # rotation, row-major (9)
    tuple[float, float, float],  # translation, mm
    float,  # rms, mm
    tuple[float, float, float, float],  # quaternion (w, x, y, z), w >= 0
]


def solve_one(source: list[Point], target: list[Point]) -> Solution | None:
    """Best rigid motion ``target ≈ R source + t`` of one frame, or None to defer to ``eigh``.

    Parameters
    ----------
    source, target : list of (x, y, z) float tuples, length m >= 3
        Corresponding points, mm, all used with equal weight, all finite.

    Returns
    -------
    tuple or None
        ``(rotation (9 floats, row-major), translation_mm (3), rms_mm,
        quaternion (w, x, y, z))``, the quaternion with the sign convention of
        :func:`facestream.calibration.kabsch.quaternions_from_rotations`;
        ``None`` when the relative eigen-gap is below :data:`WIDE_GAP` (or the
        arithmetic is not finite): the caller then uses the stacked solver.
    """
    m = len(source)
    inv_m = 1.0 / m
    sax = say = saz = sbx = sby = sbz = 0.0
    for (ax, ay, az), (bx, by, bz) in zip(source, target, strict=True):
        sax += ax
        say += ay
        saz += az
        sbx += bx
        sby += by
        sbz += bz
    sax *= inv_m
    say *= inv_m
    saz *= inv_m
    sbx *= inv_m
    sby *= inv_m
    sbz *= inv_m
    # Centred sums: cancellation-free for points far from the origin.
    xx = xy = xz = yx = yy = yz = zx = zy = zz = 0.0
    g = 0.0
    for (ax, ay, az), (bx, by, bz) in zip(source, target, strict=True):
        ax -= sax
        ay -= say
        az -= saz
        bx -= sbx
        by -= sby
        bz -= sbz
        g += ax * ax + ay * ay + az * az + bx * bx + by * by + bz * bz
        xx += ax * bx
        xy += ax * by
        xz += ax * bz
        yx += ay * bx
        yy += ay * by
        yz += ay * bz
        zx += az * bx
        zy += az * by
        zz += az * bz
    # Horn's key matrix (the layout of horn_maps.key_matrix).
    k00, k01, k02, k03 = xx + yy + zz, yz - zy, zx - xz, xy - yx
    k11, k12, k13 = xx - yy - zz, xy + yx, zx + xz
    k22, k23 = -xx + yy - zz, yz + zy
    k33 = -xx - yy + zz
    c2 = -2.0 * (
        xx * xx + xy * xy + xz * xz + yx * yx + yy * yy + yz * yz + zx * zx + zy * zy + zz * zz
    )
    c1 = -8.0 * _det3(xx, xy, xz, yx, yy, yz, zx, zy, zz)
    # det K from the 2 x 2 minors of rows (0, 1) and rows (2, 3).
    s0 = k00 * k11 - k01 * k01
    s1 = k00 * k12 - k02 * k01
    s2 = k00 * k13 - k03 * k01
    s3 = k01 * k12 - k02 * k11
    s4 = k01 * k13 - k03 * k11
    s5 = k02 * k13 - k03 * k12
    t0 = k02 * k13 - k12 * k03  # rows 2, 3 are (k02 k12 k22 k23), (k03 k13 k23 k33)
    t1 = k02 * k23 - k22 * k03
    t2 = k02 * k33 - k23 * k03
    t3 = k12 * k23 - k22 * k13
    t4 = k12 * k33 - k23 * k13
    t5 = k22 * k33 - k23 * k23
    c0 = s0 * t5 - s1 * t4 + s2 * t3 + s3 * t2 - s4 * t1 + s5 * t0
    lam = 0.5 * g
    top = lam
    for _ in range(_NEWTON_STEPS):
        lam2 = lam * lam
        p = (lam2 + c2) * lam2 + c1 * lam + c0
        dp = (4.0 * lam2 + 2.0 * c2) * lam + c1
        if dp <= 0.0:
            break
        step = p / dp
        lam -= step
        if abs(step) <= 1e-14 * top:
            break
    # Deflated cubic q(μ) = μ³ + λ1 μ² + b1 μ + b0 = P(μ) / (μ - λ1) (the
    # roots sum to zero). The gap (λ1 - λ2) / (λ1 + λ2) is at least WIDE_GAP
    # iff λ2 <= mu, iff q has no root above mu: q, q', q'' > 0 there. (λ2 >=
    # -λ1 / 3, so λ1 + λ2 > 0 whenever λ1 > 0.)
    b1 = c2 + lam * lam
    b0 = c1 + lam * b1
    mu = lam * _GAP_FACTOR
    if not (
        lam > 0.0
        and 3.0 * mu + lam > 0.0  # q''/2
        and (3.0 * mu + 2.0 * lam) * mu + b1 > 0.0  # q'
        and ((mu + lam) * mu + b1) * mu + b0 > 0.0  # q
    ):
        return None  # narrow (or not finite): eigh decides
    # q ∝ a column of adj(K - λ1 I); the largest diagonal cofactor picks it.
    a00, a11, a22, a33 = k00 - lam, k11 - lam, k22 - lam, k33 - lam
    d0 = _det3(a11, k12, k13, k12, a22, k23, k13, k23, a33)
    d1 = _det3(a00, k02, k03, k02, a22, k23, k03, k23, a33)
    d2 = _det3(a00, k01, k03, k01, a11, k13, k03, k13, a33)
    d3 = _det3(a00, k01, k02, k01, a11, k12, k02, k12, a22)
    big = max(abs(d0), abs(d1), abs(d2), abs(d3))
    if big == abs(d0):
        qw = d0
        qx = -_det3(k01, k12, k13, k02, a22, k23, k03, k23, a33)
        qy = _det3(k01, a11, k13, k02, k12, k23, k03, k13, a33)
        qz = -_det3(k01, a11, k12, k02, k12, a22, k03, k13, k23)
    elif big == abs(d1):
        qw = -_det3(k01, k02, k03, k12, a22, k23, k13, k23, a33)
        qx = d1
        qy = -_det3(a00, k01, k03, k02, k12, k23, k03, k13, a33)
        qz = _det3(a00, k01, k02, k02, k12, a22, k03, k13, k23)
    elif big == abs(d2):
        qw = _det3(k01, k02, k03, a11, k12, k13, k13, k23, a33)
        qx = -_det3(a00, k02, k03, k01, k12, k13, k03, k23, a33)
        qy = d2
        qz = -_det3(a00, k01, k02, k01, a11, k12, k03, k13, k23)
    else:
        qw = -_det3(k01, k02, k03, a11, k12, k13, k12, a22, k23)
        qx = _det3(a00, k02, k03, k01, k12, k13, k02, a22, k23)
        qy = -_det3(a00, k01, k03, k01, a11, k13, k02, k12, k23)
        qz = d3
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if not norm > 0.0:
        return None
    # The sign convention of kabsch._canonical_sign: w > 0, else the first non-zero.
    lead = qw if qw != 0.0 else qx if qx != 0.0 else qy if qy != 0.0 else qz
    if lead < 0.0:
        norm = -norm
    qw /= norm
    qx /= norm
    qy /= norm
    qz /= norm
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rotation_of(qw, qx, qy, qz)
    tx = sbx - (r00 * sax + r01 * say + r02 * saz)
    ty = sby - (r10 * sax + r11 * say + r12 * saz)
    tz = sbz - (r20 * sax + r21 * say + r22 * saz)
    sq = 0.0
    for (ax, ay, az), (bx, by, bz) in zip(source, target, strict=True):
        ex = bx - tx - (r00 * ax + r01 * ay + r02 * az)
        ey = by - ty - (r10 * ax + r11 * ay + r12 * az)
        ez = bz - tz - (r20 * ax + r21 * ay + r22 * az)
        sq += ex * ex + ey * ey + ez * ez
    return (
        (r00, r01, r02, r10, r11, r12, r20, r21, r22),
        (tx, ty, tz),
        math.sqrt(sq * inv_m),
        (qw, qx, qy, qz),
    )
