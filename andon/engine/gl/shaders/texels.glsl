// The illuminance map (照度マップ): ΔE of some lights per lightmap texel of the surface
// model, rendered in uv space. Positions are relative to the scene anchor; the relight pass
// samples the map for still lights instead of evaluating them per pixel.

#if defined VERTEX_SHADER
in vec3 in_position;
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_ids;
out vec3 v_position;
flat out vec3 v_normal;
flat out float v_layer;

void main() {
    v_position = in_position;
    v_normal = in_normal;
    v_layer = in_ids.x;
    gl_Position = vec4(in_uv * 2.0 - 1.0, 0.0, 1.0);
}
#endif

#if defined FRAGMENT_SHADER
#include "lights.glsl"
in vec3 v_position;
flat in vec3 v_normal;
flat in float v_layer;
out vec4 o_delta;

void main() {
    if (v_layer > 1.5) discard;  // CG objects have no lightmap
    o_delta = vec4(lights_illuminance(v_position, v_normal, -1, N_LIGHTS), 1.0);
}
#endif
