"""Baseline for ``facestream calibrate``: the same fit as a straightforward script.

What a lab would write with numpy and scipy, given the project's loader:
load the session (the same loader options ``calibrate`` uses by default),
split 1-30 / 31-50, take the rest pose, stack A, run scipy's column-pivoted
QR on all of A, solve the coefficients by least squares, and compute the
held-out RMS error. No model file, no mesh, no error-against-k curve, no
report. ``benchmarks/commands_bench.py`` times it beside the command and
checks that both select the same markers with the same held-out error.

Run: ``.venv/bin/python benchmarks/calibrate_baseline.py data/synth/a [--k 10] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence

import numpy as np
import scipy.linalg as sla
from facestream.calibration.layout import default_layout
from facestream.calibration.matrix import build_displacement_matrix
from facestream.calibration.recordings import estimate_rest_pose, load_session

# calibrate's default head markers (service/commands/_loader_options.py), in auto mode.
HEAD_MARKERS = ("FH_R", "FH_C", "FH_L", "NBR")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="the straightforward calibrate")
    p.add_argument("session", help="session folder")
    p.add_argument("--k", type=int, default=10, help="markers to select")
    p.add_argument("--json", default=None, help="write selected ids and held-out RMS here")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    layout = default_layout()
    heads = [h for h in HEAD_MARKERS if h in layout.names]
    recs = load_session(args.session, layout, head_marker_names=heads, head_alignment="auto")
    train, heldout = recs[:30], recs[30:50]
    rest = estimate_rest_pose(train)
    a = build_displacement_matrix(train, rest).matrix_mm
    sel = sla.qr(a, mode="r", pivoting=True)[1][: args.k]
    coef = np.linalg.lstsq(a[:, sel], a, rcond=None)[0]  # (k, n), C[:, S] = I
    out = {"selected_ids": [int(layout.ids[i]) for i in sel]}
    if heldout:
        h = build_displacement_matrix(heldout, rest)
        err = h.matrix_mm - h.matrix_mm[:, sel] @ coef
        out["heldout_rms_mm"] = float(np.sqrt(np.sum(err * err) / (h.n_frames_used * a.shape[1])))
    out["time_s"] = time.perf_counter() - t0
    print(json.dumps(out))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh)
    return 0


if __name__ == "__main__":
    sys.exit(main())
