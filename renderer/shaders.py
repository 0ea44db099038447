"""The GLSL programs of the face renderer.

Two compute shaders and two draw programs, all GLSL 4.30:

``BLEND_SHADER``
    One invocation per vertex: ``pos = rest + W d`` for the k drivers'
    displacements ``d`` (mm); with a reference basis (all markers) also the
    ground-truth position, and the distance between the two in ``pos.w``
    (the error heat map).
``NORMAL_SHADER``
    One invocation per vertex: the sum of ``cross(p_b - p_v, p_c - p_v)``
    over the vertex's one-ring triangles (see
    :func:`facestream.renderer.topology.vertex_one_rings`), normalised: the
    area-weighted normal of the deformed surface.
``SURFACE_VERTEX`` / ``SURFACE_FRAGMENT``
    Two-sided Blinn-Phong per vertex, coloured as skin, by one region's
    signed weight or by the error heat map.
``MARKER_VERTEX`` / ``MARKER_FRAGMENT``
    Round marker dots drawn just in front of the skin.

Storage-buffer bindings (shared with :class:`facestream.renderer.face.FaceRenderer`):
0 rest, 1 basis, 2 disp, 3 pos, 4 reference basis, 5 reference disp,
6 one-ring offsets, 7 one-ring corners, 8 normals.
"""

from __future__ import annotations

__all__ = [
    "WORKGROUP",
    "BLEND_SHADER",
    "NORMAL_SHADER",
    "SURFACE_VERTEX",
    "SURFACE_FRAGMENT",
    "MARKER_VERTEX",
    "MARKER_FRAGMENT",
]

#: ``local_size_x`` of both compute shaders: invocations per work group.
WORKGROUP = 64

BLEND_SHADER = """
#version 430
layout(local_size_x = 64) in;  // = WORKGROUP
layout(std430, binding = 0) readonly buffer Rest { vec4 rest[]; };
layout(std430, binding = 1) readonly buffer Basis { float basis[]; };
layout(std430, binding = 2) readonly buffer Disp { vec4 disp[]; };
layout(std430, binding = 3) writeonly buffer Pos { vec4 pos[]; };
layout(std430, binding = 4) readonly buffer RefBasis { float ref_basis[]; };
layout(std430, binding = 5) readonly buffer RefDisp { vec4 ref_disp[]; };
uniform int n_vertices;
uniform int k;
uniform int k_ref;
void main() {
    int v = int(gl_GlobalInvocationID.x);
    if (v >= n_vertices) return;
    vec3 d = vec3(0.0);
    int row = v * k;
    for (int j = 0; j < k; ++j) d += basis[row + j] * disp[j].xyz;
    float err = 0.0;
    if (k_ref > 0) {
        vec3 r = vec3(0.0);
        int ref_row = v * k_ref;
        for (int j = 0; j < k_ref; ++j) r += ref_basis[ref_row + j] * ref_disp[j].xyz;
        err = length(d - r);
    }
    pos[v] = vec4(rest[v].xyz + d, err);
}
"""

NORMAL_SHADER = """
#version 430
layout(local_size_x = 64) in;  // = WORKGROUP
layout(std430, binding = 3) readonly buffer Pos { vec4 pos[]; };
layout(std430, binding = 6) readonly buffer Offsets { int offsets[]; };
layout(std430, binding = 7) readonly buffer Ring { ivec2 ring[]; };
layout(std430, binding = 8) writeonly buffer Nrm { vec4 nrm[]; };
uniform int n_vertices;
void main() {
    int v = int(gl_GlobalInvocationID.x);
    if (v >= n_vertices) return;
    vec3 p = pos[v].xyz;
    vec3 n = vec3(0.0);
    for (int i = offsets[v]; i < offsets[v + 1]; ++i) {
        ivec2 bc = ring[i];
        n += cross(pos[bc.x].xyz - p, pos[bc.y].xyz - p);
    }
    float len = length(n);
    nrm[v] = vec4(len > 0.0 ? n / len : vec3(0.0, 0.0, 1.0), 0.0);
}
"""

SURFACE_VERTEX = """
#version 430
// Lighting is evaluated per vertex (Blinn-Phong, Gouraud-interpolated): with
// ~10k vertices a triangle covers a few pixels at 512 px, so it looks the
// same as per-pixel shading and keeps llvmpipe's fragment work minimal.
uniform mat4 view;
uniform mat4 proj;
uniform int colour_mode;       // 0 skin, 1 signed region weight, 2 error heat map
uniform float heat_range;
in vec4 in_pos;                // xyz blended position (mm), w error (mm)
in vec4 in_nrm;
in float in_scalar;
out vec3 v_front;
out vec3 v_back;
vec3 heat(float t) {           // blue, cyan, yellow, red
    t = clamp(t, 0.0, 1.0);
    return clamp(vec3(1.5 * t - 0.25, 1.6 - abs(2.4 * t - 1.3), 1.2 - 2.0 * t), 0.0, 1.0);
}
vec3 shade(vec3 n, vec3 base, vec3 to_eye) {
    vec3 light = normalize(vec3(-0.35, 0.45, 0.82));
    float diffuse = max(dot(n, light), 0.0);
    float fill = max(dot(n, normalize(vec3(0.6, -0.1, 0.8))), 0.0);
    float spec = pow(max(dot(n, normalize(light + to_eye)), 0.0), 40.0) * 0.18;
    vec3 c = base * (0.18 + 0.72 * diffuse + 0.22 * fill) + vec3(spec);
    return pow(clamp(c, 0.0, 1.0), vec3(1.0 / 1.15));
}
void main() {
    vec4 eye = view * vec4(in_pos.xyz, 1.0);
    vec3 n = normalize(mat3(view) * in_nrm.xyz);
    vec3 to_eye = normalize(-eye.xyz);
    vec3 base = vec3(0.86, 0.68, 0.58);
    if (colour_mode == 1) {
        float s = clamp(in_scalar, -1.0, 1.0);
        base = s >= 0.0 ? mix(vec3(0.92), vec3(0.9, 0.1, 0.08), s)
                        : mix(vec3(0.92), vec3(0.1, 0.2, 0.9), -s);
    } else if (colour_mode == 2) {
        base = heat(in_pos.w / heat_range);
    }
    v_front = shade(n, base, to_eye);
    v_back = shade(-n, base * 0.35, to_eye);  // inside of the lips and lids
    gl_Position = proj * eye;
}
"""

SURFACE_FRAGMENT = """
#version 430
in vec3 v_front;
in vec3 v_back;
out vec4 f_colour;
void main() {
    f_colour = vec4(gl_FrontFacing ? v_front : v_back, 1.0);
}
"""

MARKER_VERTEX = """
#version 430
uniform mat4 view;
uniform mat4 proj;
uniform float point_size;
in vec4 in_pos;
void main() {
    vec4 clip = proj * view * vec4(in_pos.xyz, 1.0);
    clip.z -= 0.004 * clip.w;  // sit just in front of the skin they are on
    gl_Position = clip;
    gl_PointSize = point_size;
}
"""

MARKER_FRAGMENT = """
#version 430
out vec4 f_colour;
void main() {
    vec2 p = gl_PointCoord * 2.0 - 1.0;
    float r2 = dot(p, p);
    if (r2 > 1.0) discard;
    f_colour = vec4(mix(vec3(0.2, 0.95, 0.3), vec3(0.05, 0.35, 0.1), r2), 1.0);
}
"""
