"""``facestream regions``: draw a model's independent regions.

Writes one PNG per selected marker (``region_<order>_<id>_<name>_map.png``,
e.g. ``region_02_40_LIP_LCN_map.png``): the frontal face layout at the
model's rest pose, coloured by that marker's coefficients (red positive,
blue negative, as Lucero & Munhall's Figs. 2-3), and ``error_vs_k.png`` from
the error-against-k curve stored in the model's metrics. When the
renderer's ``render_region_views`` is importable and a headless GL context
can be made, 3-D views of the dense mesh are written beside each map as
``region_<order>_<id>_<name>_3d.png``; otherwise a note says why they were
skipped.

A folder that holds an earlier run's maps, views or curve is refused unless
--force is given; with it those files are removed first, so no map of
another model's selection is left beside the new ones.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from facestream.calibration.layout import load_layout
from facestream.calibration.model_file import RegionModelFile, load_model
from facestream.calibration.plots import plot_error_curve, plot_region_map
from facestream.renderer.errors import RendererUnavailable
from facestream.service.commands._conventions import plain_text, refuse_overwrite

#: What a regions run writes into its folder (and --force replaces).
OUTPUT_PATTERNS = ("region_*_map.png", "region_*_3d.png", "error_vs_k.png")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "regions",
        help="write PNG maps of a model's independent regions and its error-vs-k curve",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("model", metavar="MODEL", help="model file (.npz) from 'facestream calibrate'")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace the maps, views and curve of an earlier run in the --out folder",
    )
    p.add_argument("--layout", default=None, help="check the model against this layout CSV")
    p.add_argument("--no-3d", action="store_true", help="skip the 3-D mesh views")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    earlier = sorted({p for pattern in OUTPUT_PATTERNS for p in out.glob(pattern)})
    refuse_overwrite(earlier, force=args.force)
    layout = load_layout(args.layout) if args.layout else None
    model = load_model(args.model, layout=layout)
    lay = model.layout
    # Removed only once the model has loaded: a bad model file keeps the earlier maps.
    for path in earlier:
        path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    sel = list(model.selected_indices)
    written: list[Path] = []
    for order, idx in enumerate(sel, start=1):
        mid, name = lay.ids[idx], lay.names[idx]
        written.append(
            plot_region_map(
                out / f"region_{order:02d}_{mid:02d}_{name}_map.png",
                model.rest_positions_mm,
                model.coefficients[order - 1],
                selected_index=idx,
                other_selected=sel,
                labels=[str(i) for i in lay.ids],
                title=f"model {model.model_id}: region of marker {mid} {name} "
                f"(order {order}, {model.method})",
            )
        )
    curve = model.metrics.get("k_curve") or []
    if curve:
        written.append(
            plot_error_curve(
                out / "error_vs_k.png",
                curve,
                chosen_k=model.k,
                title=f"model {model.model_id}: RMS error against k ({curve[0].get('method')})",
            )
        )
    else:
        print(
            "note: the model stores no error-vs-k curve; error_vs_k.png not written",
            file=sys.stderr,
        )
    if not args.no_3d:
        written.extend(_views_3d(model, out))
    for p in written:
        print(p)
    return 0


def _views_3d(model: RegionModelFile, out: Path) -> list[Path]:
    if model.mesh is None:
        print("note: the model has no dense mesh; 3-D views skipped", file=sys.stderr)
        return []
    try:
        # Optional: moderngl and its GL libraries are needed for the 3-D views only.
        from facestream.renderer.region_view import render_region_views
    except ImportError as exc:
        print(
            f"note: 3-D region views unavailable ({exc}); wrote the 2-D maps only", file=sys.stderr
        )
        return []
    lay = model.layout
    with tempfile.TemporaryDirectory(prefix=".region_3d.", dir=out) as tmp:
        try:
            paths = [Path(p) for p in (render_region_views(model, tmp) or [])]
        except (RendererUnavailable, ImportError) as exc:
            print(f"note: no headless OpenGL context ({exc}); 3-D views skipped", file=sys.stderr)
            return []
        # The renderer names its files region_<order>_<name>.png, in selection order;
        # renamed beside the 2-D maps so the pair differs only in _map / _3d.
        final: list[Path] = []
        for order, (src, idx) in enumerate(
            zip(paths, model.selected_indices, strict=True), start=1
        ):
            dst = out / f"region_{order:02d}_{lay.ids[idx]:02d}_{lay.names[idx]}_3d.png"
            os.replace(src, dst)
            final.append(dst)
    return final
