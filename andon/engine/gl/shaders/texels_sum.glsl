// Sums of the illuminance map, added by blending: one cached light's map (same size as the
// sum, at unit gain) times u_gain (negative to take some of it away), or with N_BAKED the baked lightmaps times their gains, sampled bilinearly at this
// texel's centre in uv (as the shading pass would sample them).
#include "fullscreen.glsl"
#if defined FRAGMENT_SHADER
#if defined N_BAKED
uniform sampler2DArray u_baked;
uniform vec3 u_baked_gain[N_BAKED];
uniform vec2 u_texel;   // 1 / the sum's size
#else
#include "pixel.glsl"
uniform sampler2D u_map;
uniform vec3 u_gain;
#endif
out vec4 o_sum;

void main() {
#if defined N_BAKED
    vec2 uv = gl_FragCoord.xy * u_texel;
    vec3 s = vec3(0.0);
    for (int b = 0; b < N_BAKED; ++b)
        s += u_baked_gain[b] * texture(u_baked, vec3(uv, float(b))).rgb;
    o_sum = vec4(s, 0.0);
#else
    o_sum = vec4(u_gain * at_pixel(u_map).rgb, 0.0);
#endif
}
#endif
