"""Blendshape weights over OSC: the VMC protocol and facestream's ``/face/blend``.

``docs/protocol.md`` section 7 is normative. Two encoders, both of which own
every byte they emit (through :mod:`facestream.protocol.osc_wire`):

* :class:`VmcBlendEncoder` speaks the Virtual Motion Capture protocol
  ("VMC", the OSC dialect of VSeeFace, VMagicMirror, Warudo and VNyan) as a
  *performer*: per frame ``/VMC/Ext/OK``, ``/VMC/Ext/T``, one
  ``/VMC/Ext/Blend/Val (s name)(f value)`` per shape and last
  ``/VMC/Ext/Blend/Apply``; optionally, after ``T``, the head pose as
  ``/VMC/Ext/Bone/Pos (s "Head")(f p.x p.y p.z)(f q.x q.y q.z q.w)``.
  52 values are about 2.5 kB, more than one Ethernet datagram, so a frame
  is split into bundles of at most ``max_datagram_bytes`` and ``Apply``
  travels in the last one: a receiver
  applies a frame only after all its values arrived (UDP keeps no order
  across datagrams on the wire in general, but does on one loopback or LAN
  path, which is what VMC relies on).
* :class:`BlendOscEncoder` is the compact form for Pd/Max and experiment
  software: ``/face/blend`` with the S weights as floats, one message, and
  ``/face/blend/names`` with the S names as strings, which the sender repeats
  every few seconds so that a receiver started late learns them.

The bundles are built once at construction, as templates (:class:`_FrameLayout`,
one with the head bone and one without): every OSC element is 4-byte aligned,
so each number of a frame (the timetag, the tracking status, ``T``, the
bone's 7 floats, the S weights) is one or two big-endian u32 words at a fixed
place, and a batch of frames is the templates copied with those words
written, a few numpy operations for the whole batch. The split into bundles
is :func:`facestream.protocol.osc_records.pack_bundles`' rule, applied once
to the template's messages.

Axes. VMC bone poses are Unity's: metres, left-handed, +x right, +y up, +z
forward (the avatar's front). facestream's head coordinates are
right-handed with +x toward the subject's *left*, +y up, +z forward, in
mm. The change is a mirror of x: ``p_unity = 0.001 (-x, y, z)``, and a
rotation ``q = (w, x, y, z)`` becomes ``(x, -y, -z, w)`` in VMC's (x, y, z,
w) order (a mirror turns a rotation about axis ``a`` into one about ``(a_x,
-a_y, -a_z)`` by the same angle). VMC's bone position is the bone's local
position on the avatar, which a face tracker cannot know; the caller's
position (the service sends the head's movement since the first frame) is
sent as it is, and a receiver that applies bone positions should have that
off for this sender (docs/protocol.md section 7).

A frame the face is not tracked in (held,
:data:`~facestream.protocol.frame_flags.FLAG_HELD`, or head lost,
:data:`~facestream.protocol.frame_flags.FLAG_HEAD_LOST`) repeats the last
good frame's weights, and VMC's ``/VMC/Ext/OK`` then reports tracking status
0 ("lost"), so an avatar app can show that the face is not being tracked; a
measured or filled frame reports 1. The caller says which (``tracking``).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import LocalProtocolError
from .osc_records import pack_bundles
from .osc_wire import (
    _BUNDLE_OVERHEAD,
    _BUNDLE_TAG,
    DEFAULT_MAX_DATAGRAM_BYTES,
    _pack_u32,
    _pack_u64,
    encode_osc_message,
    osc_string,
    unix_to_ntp,
)

__all__ = [
    "VMC_MARIONETTE_PORT",
    "VMC_PERFORMER_PORT",
    "BlendOscEncoder",
    "VmcBlendEncoder",
]

VMC_MARIONETTE_PORT = 39539
"""Where an avatar app (a VMC "Marionette") listens by default."""
VMC_PERFORMER_PORT = 39540
"""Where a VMC "Performer" (a tracker) listens by default."""

_VAL_HEAD = osc_string("/VMC/Ext/Blend/Val") + osc_string(",sf")
_APPLY = encode_osc_message("/VMC/Ext/Blend/Apply")
# /VMC/Ext/OK (i loaded)(i calibration state)(i calibration mode)(i tracking status):
# loaded 1, calibrated (3), normal mode (0); tracking 1 ok, 0 lost.
_OK = {status: encode_osc_message("/VMC/Ext/OK", 1, 3, 0, status) for status in (0, 1)}
_T_HEAD = osc_string("/VMC/Ext/T") + osc_string(",f")
_BONE_HEAD = osc_string("/VMC/Ext/Bone/Pos") + osc_string(",sfffffff") + osc_string("Head")
# Head coordinates (mm, right-handed, +x subject's left) -> Unity (m, left-handed, +x right):
# position (x, y, z) -> 0.001 (-x, y, z); quaternion (w, x, y, z) -> (x, -y, -z, w).
_POSE_TO_UNITY = np.array(
    [
        [-1e-3, 0, 0, 0, 0, 0, 0],
        [0, 1e-3, 0, 0, 0, 0, 0],
        [0, 0, 1e-3, 0, 0, 0, 0],
        [0, 0, 0, 0, 1.0, 0, 0],
        [0, 0, 0, 0, 0, -1.0, 0],
        [0, 0, 0, 0, 0, 0, -1.0],
        [0, 0, 0, 1.0, 0, 0, 0],
    ]
).T  # row vector (N, 7) @ this -> (N, 7) Unity order


def _check_names(names: Sequence[str]) -> tuple[str, ...]:
    out = tuple(names)
    if not out or len(set(out)) != len(out):
        raise LocalProtocolError("blendshape names must be non-empty and distinct")
    for n in out:
        if not n or not n.isascii() or not n.isprintable():
            raise LocalProtocolError(f"blendshape name {n!r} is not printable ASCII")
    return out


def _weights(values: ArrayLike, n_frames: int, n_shapes: int) -> NDArray[np.float32]:
    w = np.asarray(values, dtype=np.float64)
    if w.shape != (n_frames, n_shapes):
        raise LocalProtocolError(f"weights must have shape ({n_frames}, {n_shapes}), got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise LocalProtocolError("weights contain NaN or infinity")
    return w.astype(">f4")


class VmcBlendEncoder:
    """A frame of blendshape weights as VMC bundles.

    Parameters
    ----------
    names : sequence of str, length S
        Shape names, sent as they are (VMC matches them case-sensitively).
    max_datagram_bytes : int
        Largest bundle emitted (default 1472: one 1500-byte Ethernet frame).

    Examples
    --------
    >>> enc = VmcBlendEncoder(["jawOpen", "eyeBlinkLeft"])
    >>> [len(d) for d in enc.encode_batch([[0.5, 0.0]], times_s=[1.0], timetags_s=[0.0])[0]]
    [200]
    """

    def __init__(
        self, names: Sequence[str], *, max_datagram_bytes: int = DEFAULT_MAX_DATAGRAM_BYTES
    ) -> None:
        self.names = _check_names(names)
        self._heads = [_VAL_HEAD + osc_string(n) for n in self.names]
        self.max_datagram_bytes = int(max_datagram_bytes)
        # The largest element: OK, T, the head bone, the longest value, Apply.
        largest = max(len(_OK[1]), len(_BONE_HEAD) + 28, max(len(h) for h in self._heads) + 4)
        if self.max_datagram_bytes < _BUNDLE_OVERHEAD + 4 + largest + 4 + len(_APPLY):
            raise LocalProtocolError(f"max_datagram_bytes {max_datagram_bytes} is too small")
        self._layouts = {
            bone: _FrameLayout(self._heads, bone, self.max_datagram_bytes) for bone in (False, True)
        }

    def encode_batch(
        self,
        weights: ArrayLike,
        *,
        times_s: ArrayLike,
        timetags_s: ArrayLike,
        tracking: ArrayLike | None = None,
        head_poses: ArrayLike | None = None,
        head_valid: ArrayLike | None = None,
    ) -> list[list[bytes]]:
        """The bundles of each frame, in order; ``Apply`` ends each frame's last bundle.

        Parameters
        ----------
        weights : array_like, shape (N, S)
            Finite weights (sent as float32).
        times_s : array_like, shape (N,)
            ``/VMC/Ext/T``: seconds since the stream started.
        timetags_s : array_like, shape (N,)
            Capture times, unix s, for the bundle timetags.
        tracking : array_like of bool, shape (N,), optional
            False for a frame the face is not tracked in (held, head lost):
            ``/VMC/Ext/OK`` tracking status 0; default all True.
        head_poses : array_like, shape (N, 7), optional
            The head bone's pose in head coordinates: position mm, then
            quaternion (w, x, y, z); sent as ``/VMC/Ext/Bone/Pos Head`` in
            Unity's axes (module docstring). Default: no bone message.
        head_valid : array_like of bool, shape (N,), optional
            Frames whose ``head_poses`` row is sent (default all); a frame
            without a pose sends no bone message, so the avatar holds its head.
        """
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
        n = len(t)
        w = _weights(weights, n, len(self.names))
        tags = np.asarray(timetags_s, dtype=np.float64).reshape(-1)
        ok = np.ones(n, dtype=bool) if tracking is None else np.asarray(tracking, dtype=bool)
        if tags.shape != (n,) or ok.shape != (n,) or not np.all(np.isfinite(t)):
            raise LocalProtocolError("times_s, timetags_s and tracking need one entry a frame")
        bones, has_bone = self._head_bones(head_poses, head_valid, n)
        words = np.empty((n, _W_WEIGHTS + len(self.names)), dtype=">u4")
        for i in range(n):  # unix_to_ntp: Python ints, exact
            ntp = unix_to_ntp(float(tags[i]))
            words[i, _W_NTP] = ntp >> 32
            words[i, _W_NTP + 1] = ntp & 0xFFFFFFFF
        words[:, _W_OK] = ok
        words[:, _W_T] = t.astype(">f4").view(">u4")
        words[:, _W_BONE:_W_WEIGHTS] = bones.view(">u4")
        words[:, _W_WEIGHTS:] = w.view(">u4")
        if not has_bone.any():
            return self._layouts[False].encode(words)
        if has_bone.all():
            return self._layouts[True].encode(words)
        out: list[list[bytes]] = [[] for _ in range(n)]
        for bone in (False, True):
            rows = np.flatnonzero(has_bone == bone)
            frames = self._layouts[bone].encode(words[rows])
            for row, frame in zip(rows.tolist(), frames, strict=True):
                out[row] = frame
        return out

    @staticmethod
    def _head_bones(
        poses: ArrayLike | None, valid: ArrayLike | None, n: int
    ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        """Each frame's head bone in Unity's axes (N, 7) big-endian float32, and which are sent."""
        if poses is None:
            return np.zeros((n, 7), dtype=">f4"), np.zeros(n, dtype=bool)
        p = np.asarray(poses, dtype=np.float64)
        keep = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        if p.shape != (n, 7) or keep.shape != (n,):
            raise LocalProtocolError(
                f"head_poses must have shape ({n}, 7) and head_valid ({n},), got "
                f"{p.shape} and {keep.shape}"
            )
        if not np.all(np.isfinite(p[keep])):
            raise LocalProtocolError("head_poses contain NaN or infinity")
        unity = np.where(keep[:, None], p, 0.0) @ _POSE_TO_UNITY
        return unity.astype(">f4"), keep


# Where a frame's numbers sit in its row of u32 words (encode_batch, _FrameLayout).
_W_NTP, _W_OK, _W_T, _W_BONE, _W_WEIGHTS = 0, 2, 3, 4, 11
_SENTINEL = 0xFE000000
"""Placeholder words are ``_SENTINEL | index``: no ASCII byte, small int or
bundle size of a template has 0xFE in its top byte, so each is found once."""


class _FrameLayout:
    """The bundles of a VMC frame as u32 templates, and where its numbers go in them.

    The frame's messages are built with placeholder words (``_SENTINEL | i``
    for word ``i`` of the frame's row) and packed by ``pack_bundles``; the
    placeholders are then found in the packed bundles, so the split and the
    places come from the one packing rule.
    """

    def __init__(self, heads: list[bytes], bone: bool, max_bytes: int) -> None:
        def word(i: int) -> bytes:
            return _pack_u32(_SENTINEL | i)

        ok_head = osc_string("/VMC/Ext/OK") + osc_string(",iiii") + struct.pack(">iii", 1, 3, 0)
        msgs = [ok_head + word(_W_OK), _T_HEAD + word(_W_T)]
        if bone:
            msgs.append(_BONE_HEAD + b"".join(word(_W_BONE + j) for j in range(7)))
        msgs += [h + word(_W_WEIGHTS + j) for j, h in enumerate(heads)]
        msgs.append(_APPLY)
        ntp = ((_SENTINEL | _W_NTP) << 32) | (_SENTINEL | (_W_NTP + 1))
        self.templates: list[NDArray[np.uint32]] = []
        self.places: list[tuple[NDArray[np.intp], NDArray[np.intp]]] = []  # (columns, words)
        n_words = _W_WEIGHTS + len(heads)
        found: list[int] = []
        for bundle in pack_bundles(ntp, msgs, max_bytes):
            tmpl = np.frombuffer(bundle, dtype=">u4").copy()
            cols = np.flatnonzero((tmpl & 0xFF000000) == _SENTINEL)
            src = (tmpl[cols] & 0x00FFFFFF).astype(np.intp)
            tmpl[cols] = 0
            self.templates.append(tmpl)
            self.places.append((cols, src))
            found += src.tolist()
        # The timetag is in every bundle, each other number once.
        want = [j for j in range(n_words) if bone or not _W_BONE <= j < _W_WEIGHTS]
        if sorted(set(found)) != want or len(found) != len(want) + len(self.templates) * 2 - 2:
            raise AssertionError("VMC template placeholders are not where they belong")

    def encode(self, words: NDArray[np.uint32]) -> list[list[bytes]]:
        """The bundles of each frame whose numbers are the rows of ``words`` (N, W)."""
        n = words.shape[0]
        per_bundle: list[list[bytes]] = []
        for tmpl, (cols, src) in zip(self.templates, self.places, strict=True):
            out = np.empty((n, tmpl.shape[0]), dtype=">u4")
            out[...] = tmpl
            out[:, cols] = words[:, src]
            data = out.tobytes()
            size = 4 * tmpl.shape[0]
            per_bundle.append([data[i : i + size] for i in range(0, n * size, size)])
        return [list(frame) for frame in zip(*per_bundle, strict=True)]


class BlendOscEncoder:
    """``/face/blend`` (S floats) and ``/face/blend/names`` (S strings).

    Parameters
    ----------
    names : sequence of str, length S
    prefix : str
        Address prefix, default ``"/face"``.
    bundle : bool
        Wrap each frame's message in a bundle timed at the capture time.
    """

    def __init__(self, names: Sequence[str], *, prefix: str = "/face", bundle: bool = True) -> None:
        self.names = _check_names(names)
        self.bundle = bundle
        s = len(self.names)
        self._head = osc_string(f"{prefix}/blend") + osc_string("," + "f" * s)
        self.names_message = encode_osc_message(f"{prefix}/blend/names", *self.names)
        """The ``/face/blend/names`` message: send it once and every few seconds."""

    def encode_batch(self, weights: ArrayLike, *, timetags_s: ArrayLike) -> list[bytes]:
        """One datagram per frame.

        Parameters
        ----------
        weights : array_like, shape (N, S)
        timetags_s : array_like, shape (N,)
            Capture times, unix s (ignored without bundles).
        """
        tags = np.asarray(timetags_s, dtype=np.float64).reshape(-1)
        w = _weights(weights, len(tags), len(self.names))
        out: list[bytes] = []
        for i in range(len(tags)):
            msg = self._head + w[i].tobytes()
            if self.bundle:
                tt = unix_to_ntp(float(tags[i])) if math.isfinite(tags[i]) else 1
                msg = _BUNDLE_TAG + _pack_u64(tt) + _pack_u32(len(msg)) + msg
            out.append(msg)
        return out
