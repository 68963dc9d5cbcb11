// The illuminance map (照度マップ): ΔE of some lights per texel of an atlas (the surface
// model's lightmap, or the CG objects' chart per triangle), rendered in uv space at depth
// `u_depth` (the triangles in front of their grown padding, illum_map.py). Positions are
// relative to the scene anchor; the shading passes sample the map for still lights instead
// of evaluating them per pixel.

#if defined VERTEX_SHADER
in vec3 in_position;
in vec3 in_normal;
in vec2 in_uv;
uniform float u_depth;
out vec3 v_position;
flat out vec3 v_normal;

void main() {
    v_position = in_position;
    v_normal = in_normal;
    gl_Position = vec4(in_uv * 2.0 - 1.0, u_depth * 2.0 - 1.0, 1.0);
}
#endif

#if defined FRAGMENT_SHADER
#include "lights.glsl"
in vec3 v_position;
flat in vec3 v_normal;
out vec4 o_delta;

void main() {
    o_delta = vec4(lights_illuminance(v_position, v_normal, -1, N_LIGHTS), 1.0);
}
#endif
