// Sums of the illuminance map, written or added by blending: up to eight cached lights' maps
// (N_MAPS, each the sum's size, at unit gain) times their gains u_gain (negative to take
// some of one away), and with N_BAKED the baked lightmaps times their gains, sampled
// bilinearly at this texel's centre in uv (as the shading pass would sample them). One pass
// for many maps reads each once and writes the sum once: on a software rasteriser a
// blended pass per map reads and writes the whole sum again for every map.
#include "fullscreen.glsl"
#if defined FRAGMENT_SHADER
#include "pixel.glsl"
#if N_MAPS > 0
uniform vec3 u_gain[N_MAPS];
uniform sampler2D u_map0;
#endif
#if N_MAPS > 1
uniform sampler2D u_map1;
#endif
#if N_MAPS > 2
uniform sampler2D u_map2;
#endif
#if N_MAPS > 3
uniform sampler2D u_map3;
#endif
#if N_MAPS > 4
uniform sampler2D u_map4;
#endif
#if N_MAPS > 5
uniform sampler2D u_map5;
#endif
#if N_MAPS > 6
uniform sampler2D u_map6;
#endif
#if N_MAPS > 7
uniform sampler2D u_map7;
#endif
#if defined N_BAKED
uniform sampler2DArray u_baked;
uniform vec3 u_baked_gain[N_BAKED];
uniform vec2 u_texel;   // 1 / the sum's size
#endif
out vec4 o_sum;

void main() {
    vec3 s = vec3(0.0);
#if N_MAPS > 0
    s += u_gain[0] * at_pixel(u_map0).rgb;
#endif
#if N_MAPS > 1
    s += u_gain[1] * at_pixel(u_map1).rgb;
#endif
#if N_MAPS > 2
    s += u_gain[2] * at_pixel(u_map2).rgb;
#endif
#if N_MAPS > 3
    s += u_gain[3] * at_pixel(u_map3).rgb;
#endif
#if N_MAPS > 4
    s += u_gain[4] * at_pixel(u_map4).rgb;
#endif
#if N_MAPS > 5
    s += u_gain[5] * at_pixel(u_map5).rgb;
#endif
#if N_MAPS > 6
    s += u_gain[6] * at_pixel(u_map6).rgb;
#endif
#if N_MAPS > 7
    s += u_gain[7] * at_pixel(u_map7).rgb;
#endif
#if defined N_BAKED
    vec2 uv = gl_FragCoord.xy * u_texel;
    for (int b = 0; b < N_BAKED; ++b)
        s += u_baked_gain[b] * texture(u_baked, vec3(uv, float(b))).rgb;
#endif
    o_sum = vec4(s, 0.0);
}
#endif
