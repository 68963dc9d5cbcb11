// The relighting pass over both eyes side by side: c' = f(tone · E + ΔE) per pixel,
// where E is f⁻¹ of the captured code (real surfaces, background) or the real-illuminance
// estimate of a CG object or shell, and ΔE the virtual and baked light (lights.glsl).

#include "fullscreen.glsl"

#if defined FRAGMENT_SHADER
#include "response.glsl"
#include "lights.glsl"

uniform sampler2D u_captured;   // both eyes' captured RGB, side by side, row 0 = image top
uniform sampler2D u_g0;         // position (relative to the frame origin), layer
uniform sampler2D u_g1;         // normal, material
uniform sampler2D u_g2;         // lightmap uv, object
uniform vec3 u_tone;
uniform int u_default_material;
uniform int u_eye_width;
uniform float u_inv_exposure[N_VIEWS];  // 1 / each view's exposure (f⁻¹(c) / exposure)
#if N_CG > 0
uniform vec3 u_virtual_e_cg[N_CG];     // f⁻¹(f(E estimate)) per CG object, lux
#endif
#if N_LIGHTS > 0
uniform vec3 u_virtual_e_shell[N_LIGHTS];
#endif
#if N_BAKED > 0
uniform sampler2DArray u_baked;        // lux per texel, one layer per baked light
uniform vec3 u_baked_gain[N_BAKED];    // scale · colour
#endif
#if N_CACHED > 0
uniform sampler2D u_cached;            // ΔE of the still lights per lightmap texel, lux
#endif

layout(location = 0) out vec4 o_relit;
#if defined GLARE
layout(location = 1) out vec4 o_glare;
#endif

void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    vec3 captured = texelFetch(u_captured, px, 0).rgb * 255.0;
    vec4 g0 = texelFetch(u_g0, px, 0);
    int layer = int(g0.w + 0.5);
    float inv_exposure = u_inv_exposure[min(px.x / u_eye_width, N_VIEWS - 1)];
    vec3 relit;
    if (layer == 0) {
        vec3 e0 = inverse3(u_default_material, captured) * inv_exposure;
        relit = forward3(u_default_material, u_tone * e0);
    } else {
        vec4 g1 = texelFetch(u_g1, px, 0);
        vec4 g2 = texelFetch(u_g2, px, 0);
        int m = int(g1.w + 0.5);
        int obj = int(g2.z + 0.5);
        vec3 e;
        if (layer == 1) {
            e = inverse3(m, captured) * inv_exposure;
#if N_CG > 0
        } else if (layer == 2) {
            e = u_virtual_e_cg[obj];
#endif
        } else {
#if N_LIGHTS > 0
            e = u_virtual_e_shell[obj];
#else
            e = vec3(0.0);
#endif
        }
        vec3 delta = vec3(0.0);
#if N_LIGHTS > 0
        delta += lights_illuminance(g0.xyz, g1.xyz, layer == 3 ? obj : -1,
                                    layer == 1 ? N_LIVE : N_LIGHTS);
#endif
        if (layer == 1) {
#if N_BAKED > 0
            for (int b = 0; b < N_BAKED; ++b)
                delta += u_baked_gain[b] * texture(u_baked, vec3(g2.xy, float(b))).rgb;
#endif
#if N_CACHED > 0
            delta += texture(u_cached, g2.xy).rgb;
#endif
        }
        relit = forward3(m, u_tone * e + delta);
    }
#if defined GLARE
    o_relit = vec4(relit, 1.0);
    o_glare = vec4(layer == 3 ? relit : vec3(0.0), 1.0);
#else
    o_relit = vec4(relit / 255.0, 1.0);
#endif
}
#endif
