"""The state of each output frame, carried by every output (OSC, LSL, the web console).

A reconstructed frame is *measured* (every selected marker observed),
*filled* (some occluded or absent selected markers were estimated from the
observed ones) or *held* (too few were observed, so the last good frame is
repeated); separately, its head pose is valid, lost, or not applicable. One
int carries all of it (``docs/protocol.md`` section 3.1 is normative):

====  =====================================================================
bit   meaning
====  =====================================================================
0     FILLED: selected markers were filled in
1     HELD: the frame repeats the last good frame (nothing was measured)
2     HEAD_POSE: head motion was removed; the head pose is valid
3     HEAD_LOST: the stream carries head reference markers, but this
      frame's could not give a pose (hidden, too few, collinear); a stream
      without any is taken to be in head coordinates already
8-15  the number of selected markers that were not observed (0..255)
====  =====================================================================

A frame with none of bits 0, 1 is measured. Bits 4-7 and 16-30 are
reserved and 0.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "FLAG_FILLED",
    "FLAG_HEAD_LOST",
    "FLAG_HEAD_POSE",
    "FLAG_HELD",
    "MISSING_SHIFT",
    "describe_flags",
    "wire_flag",
    "wire_flags",
]

FLAG_FILLED = 1
FLAG_HELD = 2
FLAG_HEAD_POSE = 4
FLAG_HEAD_LOST = 8
MISSING_SHIFT = 8
_STATE_BITS = FLAG_FILLED | FLAG_HELD | FLAG_HEAD_POSE | FLAG_HEAD_LOST


def wire_flags(flags: ArrayLike, n_missing: ArrayLike) -> NDArray[np.int64]:
    """The flags int of each frame as sent: state bits, and the unobserved count in bits 8-15.

    Parameters
    ----------
    flags : array_like of int, shape (N,)
        State bits (``FLAG_*``).
    n_missing : array_like of int, shape (N,)
        Selected markers not observed in each frame (clipped to 255).
    """
    state = np.asarray(flags, dtype=np.int64) & _STATE_BITS
    # np.clip costs several µs of dtype checks per call; two ufuncs do not.
    missing = np.minimum(np.maximum(np.asarray(n_missing, dtype=np.int64), 0), 255)
    out: NDArray[np.int64] = state | (missing << MISSING_SHIFT)
    return out


def wire_flag(flags: int, n_missing: int) -> int:
    """:func:`wire_flags` of one frame, in Python ints (the live path's form).

    Examples
    --------
    >>> wire_flag(1 | 4 | 16, 300) == int(wire_flags([1 | 4 | 16], [300])[0])
    True
    """
    # Comparisons, not min(max()): two builtin calls cost more than the rest.
    if n_missing > 255:
        n_missing = 255
    elif n_missing < 0:
        n_missing = 0
    return (flags & _STATE_BITS) | (n_missing << MISSING_SHIFT)


def describe_flags(flags: int) -> str:
    """A short human-readable state, e.g. ``"filled 2, head pose valid"``.

    Examples
    --------
    >>> describe_flags(1 | 4 | (2 << 8))
    'filled 2, head pose valid'
    >>> describe_flags(2 | 8 | (6 << 8))
    'held (6 unobserved), head pose lost'
    """
    missing = (flags >> MISSING_SHIFT) & 0xFF
    if flags & FLAG_HELD:
        text = f"held ({missing} unobserved)"
    elif flags & FLAG_FILLED:
        text = f"filled {missing}"
    else:
        text = "measured"
    if flags & FLAG_HEAD_POSE:
        text += ", head pose valid"
    elif flags & FLAG_HEAD_LOST:
        text += ", head pose lost"
    return text
