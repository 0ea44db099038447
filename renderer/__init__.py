"""Offscreen drawing of the dense face mesh (moderngl, headless EGL).

What it does: creates a standalone OpenGL context on EGL
(:func:`renderer.context.create_context`), uploads a
:class:`calibration.model_file.MeshData` once and renders it driven by the
selected markers' displacements, with the blending and the normals computed
on the GPU (:class:`renderer.face.FaceRenderer`); writes the frames to MP4,
PNG folders or memory (:func:`renderer.video.open_writer`); draws the
regions of a model (:func:`renderer.region_view.render_region_views`).

What it never does: no asyncio, no sockets, no threads of its own, no
window or X server, and no global GL context: the caller passes a context
in and every GL object is released deterministically. Importing this
package imports nothing heavy; import the submodules.

Public names
------------
renderer.context: ``create_context``, ``RendererUnavailable``, ``RendererError``
renderer.face: ``FaceRenderer``, ``CAMERAS``, ``camera_matrices``
renderer.video: ``open_writer``, ``Mp4Writer``, ``PngFolderWriter``, ``ArrayWriter``
renderer.region_view: ``render_region_views``, ``model_mesh``
"""
