// Vertex inputs of the surface model and CG objects (one row per triangle corner,
// scene_gpu.py) and their clip position. Every pass that rasterises them includes this one
// text, so the depth pre-pass and the shading pass compute the same invariant position and
// an equality depth test between them holds.
in vec3 in_position;   // metres, relative to the scene anchor
in vec3 in_normal;     // unit face normal, world axes
in vec2 in_uv;         // lightmap uv (surface only)
in vec3 in_ids;        // layer, material, object

uniform mat4 u_clip_from_anchor;   // projection · view, anchor-relative positions in
uniform vec3 u_anchor_to_origin;   // anchor − frame origin, metres

invariant gl_Position;

vec4 clip_position() { return u_clip_from_anchor * vec4(in_position, 1.0); }
