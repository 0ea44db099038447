"""``facestream export-gltf``: a recording as an animated glTF face any viewer plays.

The model's dense mesh is linear in the selected markers' displacements
(``rest + W d``), which is what glTF morph targets are, so the clip exports
exactly: the rest mesh with normals, one morph target per selected marker
and axis (3k targets, named MARKER.x/.y/.z), and an animation "markers" of
their weights at the recording's rate. The weights are the markers'
displacements in millimetres; the mesh is in metres (glTF's unit) and each
target moves the mesh by W x 0.001 m per millimetre, so weight x target is
the vertex displacement in metres. Blender, three.js and any glTF viewer
play it with no facestream code (see docs/rig.md, glTF export).

Inputs are read as 'facestream render' reads them: a sentence file
(.c3d/.trc, head motion removed on the model's head markers, gaps held) or
a replay log (.log: decoded through protocol, head motion removed and
occlusions filled by the service's pipeline).

With --rig RIG (a rig file, or 'default' for the default face57 rig) a
second morph set follows: the rig's shapes (ARKit names) carried to the
mesh (W x each shape's field on the selected markers), animated by the
weights 'serve --vmc' would send for the same frames (with the same
--rig-smoothing), in an animation "arkit".

An existing --out file is refused unless --force is given.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from facestream.service.commands._conventions import CommandError, plain_text, refuse_overwrite
from facestream.service.commands._loader_options import add_loader_arguments
from facestream.service.commands.serve import ranged
from numpy.typing import NDArray

if TYPE_CHECKING:
    from facestream.calibration.model_file import RegionModelFile
    from facestream.renderer.gltf_export import MorphSet

__all__ = ["ExportGltfError", "register", "run"]


class ExportGltfError(CommandError, ValueError):
    """Bad arguments or input for ``facestream export-gltf`` (exit code 1)."""


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "export-gltf",
        help="export a recording as an animated glTF face (morph targets, .glb)",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--model", required=True, help="model file from 'facestream calibrate'")
    p.add_argument("--input", required=True, help="SENTENCE.c3d | SENTENCE.trc | REPLAY.log")
    p.add_argument("--out", required=True, help="the .glb file to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.add_argument(
        "--rig",
        default=None,
        metavar="RIG",
        help="also export the rig's ARKit shapes as a second morph set: a rig file "
        "(.npz) or 'default' (the default face57 rig)",
    )
    p.add_argument(
        "--rig-smoothing",
        type=ranged("rig_smoothing"),
        default=0.0,
        metavar="MM2",
        help="temporal smoothing of the ARKit weights, mm^2, as 'serve --rig-smoothing' "
        "(default 0: none)",
    )
    add_loader_arguments(
        p,
        rest_frames=False,
        layout_help="layout CSV; must match the model's layout (default: the model's)",
    )
    p.set_defaults(func=run, sentences=None)


def run(args: argparse.Namespace) -> int:
    # Lazy: the model, the render command's readers and pygltflib are not needed for --help.
    from facestream.calibration.model_file import load_model
    from facestream.renderer.gltf_export import face_gltf, write_face_glb
    from facestream.renderer.region_view import model_mesh
    from facestream.service.commands.render import load_clips

    out = Path(args.out)
    if out.suffix.lower() != ".glb":
        raise ExportGltfError(f"--out {args.out}: expected a .glb file")
    refuse_overwrite([out], force=args.force, error=ExportGltfError)
    source = Path(args.input)
    if source.is_dir():
        raise ExportGltfError(f"--input {source}: a folder; export one sentence file or log")
    model = load_model(args.model)
    selected = np.asarray(model.selected_indices, dtype=np.intp)
    clips, rate_hz = load_clips(args, model, selected, False)
    disp_sel = clips[0][0]
    if len(disp_sel) == 0:
        raise ExportGltfError(f"{source}: no frames to export")
    mesh = model_mesh(model)
    extra = None
    if args.rig is not None:
        extra = _arkit_set(args.rig, model, mesh.weights, disp_sel, args.rig_smoothing)
    names = [model.layout.names[i] for i in selected]
    gltf = face_gltf(mesh, disp_sel, rate_hz, selected_names=names, extra=extra)
    size = write_face_glb(gltf, out)
    n_targets = 3 * len(names) + (0 if extra is None else len(extra.target_names))
    print(
        f"wrote {out}: {len(disp_sel)} frames at {rate_hz:g} Hz, "
        f"{mesh.vertices_mm.shape[0]} vertices, {n_targets} morph targets, {size / 1e6:.2f} MB"
    )
    return 0


def _arkit_set(
    rig_arg: str,
    model: RegionModelFile,
    mesh_weights: NDArray[np.float64],
    disp_sel: NDArray[np.float64],
    smoothing_mm2: float,
) -> MorphSet:
    """The rig's shapes on the mesh and their weights per frame, as ``serve`` solves them."""
    from facestream.renderer.gltf_export import MorphSet
    from facestream.service.avatar_output import load_rig_for_model
    from facestream.service.config import ServeError

    try:
        rig = load_rig_for_model(None if rig_arg == "default" else rig_arg, model)
    except ServeError as exc:
        raise ExportGltfError(str(exc)) from None
    selected = list(model.selected_indices)
    w = np.asarray(mesh_weights, dtype=np.float64)
    # The mesh follows the selected markers only: a shape moves it by W times its field there.
    deltas = np.einsum("vk,skc->svc", w, rig.displacements_mm[:, selected])
    # serve solves on every reconstructed marker's displacement from the session's rest.
    weights = rig.solve_displacements(model.reconstruct(disp_sel), smoothing_mm2=smoothing_mm2)
    return MorphSet("arkit", tuple(rig.names), deltas, weights)
