"""``facestream export-gltf``: the GLB loads, validates and replays the model's mesh.

Its morph targets are re-evaluated here from the file's own bytes
(``base + Σ weight_i · target_i`` at keyframe t, in metres) and compared
with the mesh the pipeline computes for the same frame (``rest + W·disp``)
to 1e-4 mm. The Khronos glTF validator (npm ``gltf-validator``, installed
by setup.sh's ``npm ci --prefix service/web``) runs where Node.js and the
package are present, and so does three.js's own GLTFLoader (the console's
pinned three.js), which must find the named morph targets and both clips.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pygltflib
import pytest
import trimesh
from facestream.calibration.layout import default_layout
from facestream.calibration.model_file import RegionModelFile, save_model
from facestream.protocol.marker_packet import encode_packet
from facestream.protocol.replay_log import LogHeader
from facestream.service.cli import main
from facestream.service.logfile import LogWriter
from facestream.service.pipeline import FramePipeline
from service_helpers import HEAD_IDS, build_model, make_frame

REPO_ROOT = Path(__file__).resolve().parents[2]
NODE_MODULES = REPO_ROOT / "service" / "web" / "node_modules"
VALIDATOR = NODE_MODULES / "gltf-validator"
THREE_LOADER = NODE_MODULES / "three" / "examples" / "jsm" / "loaders" / "GLTFLoader.js"
# three.js's own GLTFLoader, run in Node: what a three.js page gets from the file.
THREE_SCRIPT = """
import { readFileSync } from 'node:fs';
const { GLTFLoader } = await import(process.argv[1]);
const data = readFileSync(process.argv[2]);
const buf = data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength);
new GLTFLoader().parse(buf, '', (gltf) => {
  let mesh = null;
  gltf.scene.traverse((o) => { if (o.isMesh) mesh = o; });
  console.log(JSON.stringify({
    animations: gltf.animations.map((a) => [a.name, a.duration]),
    targets: Object.keys(mesh.morphTargetDictionary),
    vertices: mesh.geometry.attributes.position.count,
  }));
}, (e) => { console.error(String(e)); process.exit(2); });
"""
N_FRAMES = 24
TOLERANCE_MM = 1e-4
_COMPONENTS = {"SCALAR": 1, "VEC3": 3}
_DTYPES = {pygltflib.FLOAT: "<f4", pygltflib.UNSIGNED_INT: "<u4"}

LAYOUT = default_layout()
LOWER_LIP = LAYOUT.index_of_name("LIP_LCN")


def _accessor(gltf: pygltflib.GLTF2, index: int) -> np.ndarray:
    """An accessor's data as float64, decoded from the GLB's binary chunk."""
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    n = _COMPONENTS[acc.type]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    raw = np.frombuffer(gltf.binary_blob(), dtype=_DTYPES[acc.componentType],
                        count=acc.count * n, offset=start)
    return raw.reshape(acc.count, n).astype(np.float64) if n > 1 else raw.astype(np.float64)


def _evaluate_mm(gltf: pygltflib.GLTF2, animation: int) -> np.ndarray:
    """Every keyframe's vertices (T, V, 3) in mm, from the morph targets and weights alone."""
    prim = gltf.meshes[0].primitives[0]
    base = _accessor(gltf, prim.attributes.POSITION)
    targets = np.stack([_accessor(gltf, t["POSITION"]) for t in prim.targets])  # (M, V, 3)
    sampler = gltf.animations[animation].samplers[0]
    weights = _accessor(gltf, sampler.output).reshape(-1, len(targets))
    return 1000.0 * (base[None] + np.einsum("tm,mvc->tvc", weights, targets))


def _write_log(path: Path, model: RegionModelFile) -> list:
    header = LogHeader(layout_name=model.layout.name, rate_hz=120.0, source="test",
                       framing="udp", start_unix_ns=0)
    frames = [make_frame(model, i, extra_ids=HEAD_IDS) for i in range(N_FRAMES)]
    with LogWriter(path, header) as writer:
        for f in frames:
            writer.append(f.device_time_us, encode_packet(f))
    return frames


def _validate(path: Path) -> dict:
    if shutil.which("node") is None:
        pytest.skip("Node.js is not installed: the Khronos glTF validator cannot run")
    if not (VALIDATOR / "package.json").exists():
        pytest.skip("npm gltf-validator missing: run 'npm ci --prefix service/web' (setup.sh)")
    script = (
        "const v = require(process.argv[1]); const fs = require('fs');"
        "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])))"
        ".then(r => console.log(JSON.stringify(r.issues)), e => { console.error(e);"
        " process.exit(2); });"
    )
    out = subprocess.run(["node", "-e", script, str(VALIDATOR), str(path)],
                         capture_output=True, text=True, timeout=120, check=True)
    return json.loads(out.stdout)


@pytest.fixture(scope="module")
def lip_model() -> RegionModelFile:
    """One selected marker (the lower lip) driving the default face surface."""
    from facestream.calibration.mesh import mesh_for_model

    c = np.zeros((1, LAYOUT.n_markers))
    c[0, LOWER_LIP] = 1.0
    rest = np.array(LAYOUT.rest_positions_mm, dtype=np.float64)
    mesh = mesh_for_model("default", LAYOUT, rest, [LOWER_LIP], c, target_vertices=1500)
    return RegionModelFile(layout=LAYOUT, rest_positions_mm=rest,
                           selected_ids=(LAYOUT.ids[LOWER_LIP],), coefficients=c,
                           head_marker_ids=(), rate_hz=120.0, method="test", mesh=mesh)


def test_replay_log_export_replays_the_pipeline_mesh_at_every_frame(tmp_path, capsys) -> None:
    model = build_model(mesh_vertices=600)
    save_model(tmp_path / "model.npz", model)
    frames = _write_log(tmp_path / "b.log", model)
    out = tmp_path / "face.glb"
    rc = main(["export-gltf", "--model", str(tmp_path / "model.npz"),
               "--input", str(tmp_path / "b.log"), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert f"{N_FRAMES} frames at 120 Hz, 600 vertices, 12 morph targets" in capsys.readouterr().out

    gltf = pygltflib.GLTF2.load(str(out))
    names = [model.layout.names[i] for i in model.selected_indices]
    assert gltf.meshes[0].extras["targetNames"] == [f"{m}.{a}" for m in names for a in "xyz"]
    assert [a.name for a in gltf.animations] == ["markers"]
    times = _accessor(gltf, gltf.animations[0].samplers[0].input)
    np.testing.assert_allclose(times, np.arange(N_FRAMES) / 120.0, rtol=1e-6)

    pipe = FramePipeline(model)
    expected = np.stack([pipe.process_frame(f).mesh_vertices_mm(0).copy() for f in frames])
    got = _evaluate_mm(gltf, 0)
    assert np.abs(got - expected).max() < TOLERANCE_MM
    assert np.abs(expected - model.mesh.vertices_mm).max() > 0.5  # the face does move

    scene = trimesh.load(out)
    (geom,) = scene.geometry.values()
    assert geom.vertices.shape == (600, 3)
    np.testing.assert_allclose(geom.vertices * 1000.0, model.mesh.vertices_mm, atol=1e-3)
    normals = _accessor(gltf, gltf.meshes[0].primitives[0].attributes.NORMAL)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)


def test_c3d_export_with_the_default_rig_adds_an_arkit_set(tmp_path, lip_model, capsys) -> None:
    from facestream.calibration.c3d_io import write_c3d
    from facestream.calibration.rig import ARKIT_NAMES
    from facestream.calibration.rig_default import default_rig

    save_model(tmp_path / "model.npz", lip_model)
    pos = np.repeat(LAYOUT.rest_positions_mm[None], N_FRAMES, axis=0).copy()
    opening = np.linspace(0.0, 8.0, N_FRAMES)
    pos[:, LOWER_LIP, 1] -= opening
    write_c3d(tmp_path / "s01.c3d", LAYOUT.names, pos, 120.0)
    out = tmp_path / "face.glb"
    rc = main(["export-gltf", "--model", str(tmp_path / "model.npz"),
               "--input", str(tmp_path / "s01.c3d"), "--out", str(out), "--rig", "default"])
    assert rc == 0, capsys.readouterr().err

    gltf = pygltflib.GLTF2.load(str(out))
    names = gltf.meshes[0].extras["targetNames"]
    assert names == ["LIP_LCN.x", "LIP_LCN.y", "LIP_LCN.z", *ARKIT_NAMES]
    assert [a.name for a in gltf.animations] == ["markers", "arkit"]
    disp = np.zeros((N_FRAMES, 1, 3))
    disp[:, 0, 1] = -opening
    w = lip_model.mesh.weights
    expected = lip_model.mesh.vertices_mm[None] + np.einsum("vk,tkc->tvc", w, disp)
    assert np.abs(_evaluate_mm(gltf, 0) - expected).max() < TOLERANCE_MM

    # The ARKit clip: the weights serve would send, on the shapes carried to the mesh.
    rig = default_rig()
    weights = rig.solve_displacements(lip_model.reconstruct(disp))
    assert weights[-1].max() > 0.05  # the lip drop reads as some shape
    fields = rig.displacements_mm[:, [LOWER_LIP]]
    arkit_expected = lip_model.mesh.vertices_mm[None] + np.einsum(
        "ts,vk,skc->tvc", weights, w, fields)
    assert np.abs(_evaluate_mm(gltf, 1) - arkit_expected).max() < TOLERANCE_MM
    # --rig-smoothing: the smoothed weights serve --rig-smoothing would send.
    smooth = tmp_path / "smooth.glb"
    assert main(["export-gltf", "--model", str(tmp_path / "model.npz"), "--input",
                 str(tmp_path / "s01.c3d"), "--out", str(smooth), "--rig", "default",
                 "--rig-smoothing", "40"]) == 0
    smoothed = pygltflib.GLTF2.load(str(smooth))
    got = _accessor(smoothed, smoothed.animations[1].samplers[0].output).reshape(N_FRAMES, -1)
    want = rig.solve_displacements(lip_model.reconstruct(disp), smoothing_mm2=40.0)
    np.testing.assert_allclose(got[:, 3:], want, atol=1e-6)
    assert np.abs(want - weights).max() > 0.01

    issues = _validate(out)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


def test_three_js_loads_the_morph_targets_and_animations(tmp_path, lip_model) -> None:
    if shutil.which("node") is None or not THREE_LOADER.exists():
        pytest.skip("Node.js or three.js missing: run 'npm ci --prefix service/web' (setup.sh)")
    from facestream.calibration.c3d_io import write_c3d
    from facestream.calibration.rig import ARKIT_NAMES

    save_model(tmp_path / "model.npz", lip_model)
    pos = np.repeat(LAYOUT.rest_positions_mm[None], N_FRAMES, axis=0).copy()
    pos[:, LOWER_LIP, 1] -= np.linspace(0.0, 8.0, N_FRAMES)
    write_c3d(tmp_path / "s01.c3d", LAYOUT.names, pos, 120.0)
    out = tmp_path / "face.glb"
    assert main(["export-gltf", "--model", str(tmp_path / "model.npz"), "--input",
                 str(tmp_path / "s01.c3d"), "--out", str(out), "--rig", "default"]) == 0
    run = subprocess.run(["node", "--input-type=module", "-e", THREE_SCRIPT, str(THREE_LOADER),
                          str(out)], capture_output=True, text=True, timeout=120, check=True)
    got = json.loads(run.stdout)
    assert got["targets"] == ["LIP_LCN.x", "LIP_LCN.y", "LIP_LCN.z", *ARKIT_NAMES]
    assert got["vertices"] == lip_model.mesh.vertices_mm.shape[0]
    duration = (N_FRAMES - 1) / 120.0
    assert [name for name, _ in got["animations"]] == ["markers", "arkit"]
    assert all(abs(d - duration) < 1e-6 for _, d in got["animations"])


def test_validator_accepts_the_replay_log_export(tmp_path) -> None:
    model = build_model(mesh_vertices=300)
    save_model(tmp_path / "model.npz", model)
    _write_log(tmp_path / "b.log", model)
    out = tmp_path / "face.glb"
    assert main(["export-gltf", "--model", str(tmp_path / "model.npz"),
                 "--input", str(tmp_path / "b.log"), "--out", str(out)]) == 0
    issues = _validate(out)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


def test_bad_arguments_give_one_line_errors(tmp_path, capsys) -> None:
    model = build_model(mesh_vertices=300)
    save_model(tmp_path / "model.npz", model)
    base = ["export-gltf", "--model", str(tmp_path / "model.npz")]
    assert main([*base, "--input", str(tmp_path), "--out", str(tmp_path / "x.gltf")]) == 1
    assert "expected a .glb file" in capsys.readouterr().err
    assert main([*base, "--input", str(tmp_path), "--out", str(tmp_path / "x.glb")]) == 1
    assert "a folder; export one sentence file or log" in capsys.readouterr().err
    assert main([*base, "--input", str(tmp_path / "no.c3d"), "--out",
                 str(tmp_path / "x.glb")]) == 1
    assert "no such file or folder" in capsys.readouterr().err
    _write_log(tmp_path / "b.log", model)
    assert main([*base, "--input", str(tmp_path / "b.log"), "--out", str(tmp_path / "x.glb"),
                 "--rig", str(tmp_path / "missing.npz")]) == 1
    assert "no such rig file" in capsys.readouterr().err
    assert not (tmp_path / "x.glb").exists()
