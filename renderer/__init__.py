"""Offscreen drawing of the dense face mesh (moderngl, headless EGL).

What it does: creates a standalone OpenGL context on EGL
(:func:`facestream.renderer.context.create_context`), uploads a
:class:`facestream.calibration.model_file.MeshData` once and renders it driven by the
selected markers' displacements, with the blending and the normals computed
on the GPU (:class:`facestream.renderer.face.FaceRenderer`); writes the frames to MP4,
PNG folders or memory (:func:`facestream.renderer.video.open_writer`); draws the
regions of a model (:func:`facestream.renderer.region_view.render_region_views`).

What it never does: no asyncio, no sockets, no threads of its own, no
window or X server, and no global GL context: the caller passes a context
in and every GL object is released deterministically. Importing this
package imports nothing heavy; import the submodules.

Public names
------------
renderer.context: ``create_context``, ``gl_flush``; ``RendererUnavailable`` and
``RendererError`` (defined in renderer.errors, which needs no OpenGL)
renderer.face: ``FaceRenderer``
renderer.cameras: ``CAMERAS``, ``camera_matrices`` (numpy only; also importable from face)
renderer.shaders: the GLSL sources; renderer.topology: ``vertex_one_rings``,
``locality_order``
renderer.video: ``open_writer``, ``Mp4Writer``, ``PngFolderWriter``, ``ArrayWriter``
renderer.region_view: ``render_region_views``, ``model_mesh``
renderer.gltf_export: ``face_gltf``, ``write_face_glb``, ``MorphSet`` (pygltflib; no GL)
"""

if not __name__.startswith("facestream."):
    # The folder sits at the top of the repository, but the package is
    # installed as facestream.renderer: a bare "import renderer" (from a source
    # checkout on sys.path) would load a second copy under a generic name.
    raise ImportError(f"import facestream.renderer, not {__name__}")
