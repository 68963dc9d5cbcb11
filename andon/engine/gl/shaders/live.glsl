// The reduced-resolution pass of the forward path (GpuSettings.live_scale > 1): ΔE of the
// lights evaluated per pixel (slots below FIXED_COUNT, shade.glsl) at 1/live_scale of the
// frame's resolution, after a depth pre-pass at that resolution; the shading pass
// (forward.glsl with LIVE_REDUCED) reads it back interpolated at its own pixels.
// LAYER: 1 real surfaces, 2 CG objects (shells stay per pixel: they are lit from inside).
//
// Output: ΔE in lux (float target), alpha the plane's key (shade.glsl plane_key; the pass
// clears it to 1e30, which no key matches, where no surface is drawn).

#if defined VERTEX_SHADER
#include "surface_vertex.glsl"
out vec3 v_position;
flat out vec3 v_normal;

void main() {
    gl_Position = clip_position();
    v_position = in_position + u_anchor_to_origin;
    v_normal = in_normal;
}
#endif

#if defined FRAGMENT_SHADER
#include "shade.glsl"
in vec3 v_position;
flat in vec3 v_normal;
layout(location = 0) out vec4 o_live;

void main() {
    o_live = vec4(lights_fixed(v_position, v_normal, -1), plane_key(v_position, v_normal));
}
#endif
