// G-buffer of the surface model and CG objects: per pixel the position relative to the
// frame origin (world axes, metres), the outward unit normal, the layer (1 surface, 2 CG),
// the material index, the lightmap uv and the object index.

#if defined VERTEX_SHADER
#include "surface_vertex.glsl"
out vec3 v_position;
flat out vec3 v_normal;
out vec2 v_uv;
flat out vec3 v_ids;

void main() {
    gl_Position = clip_position();
    v_position = in_position + u_anchor_to_origin;
    v_normal = in_normal;
    v_uv = in_uv;
    v_ids = in_ids;
}
#endif

#if defined FRAGMENT_SHADER
in vec3 v_position;
flat in vec3 v_normal;
in vec2 v_uv;
flat in vec3 v_ids;

layout(location = 0) out vec4 g_position;  // xyz position, w layer
layout(location = 1) out vec4 g_normal;    // xyz normal, w material
layout(location = 2) out vec4 g_extra;     // xy lightmap uv, z object

void main() {
    g_position = vec4(v_position, v_ids.x);
    g_normal = vec4(v_normal, v_ids.y);
    g_extra = vec4(v_uv, v_ids.z, 0.0);
}
#endif
