// G-buffer of the surface model and CG objects: per pixel the position relative to the
// frame origin (world axes, metres), the outward unit normal, the layer (1 surface, 2 CG),
// the material index, the lightmap uv and the object index.

#if defined VERTEX_SHADER
in vec3 in_position;   // metres, relative to the scene anchor
in vec3 in_normal;     // unit face normal, world axes
in vec2 in_uv;         // lightmap uv (surface only)
in vec3 in_ids;        // layer, material, object

uniform mat4 u_clip_from_anchor;   // projection · view, anchor-relative positions in
uniform vec3 u_anchor_to_origin;   // anchor − frame origin, metres

invariant gl_Position;
out vec3 v_position;
flat out vec3 v_normal;
out vec2 v_uv;
flat out vec3 v_ids;

void main() {
    gl_Position = u_clip_from_anchor * vec4(in_position, 1.0);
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
