// The per-pixel formula, shared by the deferred pass (relight.glsl) and the forward passes
// (forward.glsl, shell.glsl, background.glsl): c' = f(tone · E + ΔE), where E is f⁻¹ of
// the captured code (real surfaces, background) or the real-illuminance estimate of a CG
// object or shell, and ΔE the virtual and baked light (lights.glsl).
// Layers: 0 background (no surface), 1 real surface, 2 CG object, 3 emitter shell.

#include "response.glsl"
// real surfaces (and CG objects, with their map: CACHED_CG) stop before the slots the
// illuminance maps hold
#if defined CACHED_CG
#define CG_COUNT N_LIVE
#else
#define CG_COUNT N_LIGHTS
#endif
#if defined LAYER && LAYER == 1
#define FIXED_COUNT N_LIVE
#elif defined LAYER && LAYER == 2
#define FIXED_COUNT CG_COUNT
#elif defined LAYER
#define FIXED_COUNT N_LIGHTS
#endif
#include "lights.glsl"

uniform vec3 u_tone;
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
#if defined CACHED_CG
uniform sampler2D u_cached_cg;         // the same per texel of the CG objects' charts
#endif

// Relit codes (unclipped) of a pixel: `captured` codes, `inv_exposure` of its view, position
// `p` relative to the frame origin, unit normal `n`, lightmap `uv` (CG objects: their chart
// per triangle), object (CG) or light slot
// (shell) `obj`, and the curves `m` of its material.
vec3 shade(Curves m, int layer, vec3 captured, float inv_exposure, vec3 p, vec3 n, vec2 uv,
           int obj) {
    if (layer == 0) return forward3(m, u_tone * (inverse3(m, captured) * inv_exposure));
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
    // Light loops get counts fixed at build time where the layer is (forward passes): a
    // software rasteriser runs a loop body once even when no pixel needs it, so a loop of
    // zero lights (real surfaces when every light is in the illuminance map) must not exist.
#if N_LIGHTS > 0 && defined LAYER
    delta += lights_fixed(p, n, LAYER == 3 ? obj : -1);
#elif N_LIGHTS > 0
    delta += lights_illuminance(p, n, layer == 3 ? obj : -1,
                                layer == 1 ? N_LIVE : (layer == 2 ? CG_COUNT : N_LIGHTS));
#endif
    if (layer == 1) {
#if N_BAKED > 0
        for (int b = 0; b < N_BAKED; ++b)
            delta += u_baked_gain[b] * texture(u_baked, vec3(uv, float(b))).rgb;
#endif
#if N_CACHED > 0
        delta += texture(u_cached, uv).rgb;
#endif
    }
#if defined CACHED_CG
    if (layer == 2) delta += texture(u_cached_cg, uv).rgb;
#endif
    return forward3(m, u_tone * e + delta);
}
