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
uniform vec3 u_baked_gain[N_BAKED];    // scale · colour (less what the map sum holds)
#endif
#if defined LIVE_REDUCED
uniform sampler2D u_live;              // ΔE of the per-pixel lights at reduced resolution, lux
// (1 / frame width, 1 / height, 1 / eye width, 1 / views): the views lie side by side in
// both targets in the same proportions, so a pixel's place in the reduced one is its own
// scaled; then kept half a texel inside its own view's part (u_live_inset)
uniform vec4 u_live_frame;
uniform float u_live_inset;
#endif
#if defined LIVE_REDUCED || defined LIVE_PASS
// A key of the plane a flat triangle lies in: its offset seen from a far point, so planes
// through one line (a room's corner) differ too. The reduced pass stores it beside ΔE (and
// 1e30 where no surface is); a pixel interpolates only the texels of its own plane, so ΔE
// is not blurred across silhouettes and creases. Metres; positions relative to the frame
// origin lie within the scene, so 1 mm is far above the float32 rounding of the key.
#define LIVE_KEY_TOLERANCE 1e-3
float plane_key(vec3 p, vec3 n) { return dot(n, p + vec3(101.3, 211.7, 307.1)); }
#endif
#if N_CACHED > 0
uniform sampler2D u_cached;            // ΔE of the still lights per lightmap texel, lux
#endif
#if defined CACHED_CG
uniform sampler2D u_cached_cg;         // the same per texel of the CG objects' charts
#endif
// Lights in the maps whose gain is changing (a dimmer drag): their own maps, at unit gain,
// times the gain now less the gain the sum holds them with (engine.py DIMMED_MAX)
#if defined N_DIMMED && N_DIMMED > 0
uniform sampler2D u_dimmed0;
#if N_DIMMED > 1
uniform sampler2D u_dimmed1;
#endif
uniform vec3 u_dimmed_gain[N_DIMMED];
#endif
#if defined N_DIMMED_CG && N_DIMMED_CG > 0
uniform sampler2D u_dimmed_cg0;
#if N_DIMMED_CG > 1
uniform sampler2D u_dimmed_cg1;
#endif
uniform vec3 u_dimmed_cg_gain[N_DIMMED_CG];
#endif

// Relit codes (in [0, 255]: every curve clamps; not rounded) of a pixel: `captured` codes,
// `inv_exposure` of its view, position `p` relative to the frame origin, unit normal `n`,
// lightmap `uv` (CG objects: their chart per triangle), object (CG) or light slot (shell)
// `obj`, and the curves `m` of its material.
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
#if defined LIVE_REDUCED
    // interpolated from the reduced-resolution pass (live.glsl), bilinearly among the four
    // texels around that lie in this pixel's plane
    float eye = floor(gl_FragCoord.x * u_live_frame.z);
    vec2 st = gl_FragCoord.xy * u_live_frame.xy;
    st.x = clamp(st.x, eye * u_live_frame.w + u_live_inset,
                 (eye + 1.0) * u_live_frame.w - u_live_inset);
    vec2 size = vec2(textureSize(u_live, 0));
    vec2 xy = st * size - 0.5;
    vec2 b = floor(xy);
    vec2 f = xy - b;
    // the four texels around, read at their centres (NEAREST: cheaper than texelFetch)
    vec2 c0 = (max(b, vec2(0.0)) + 0.5) / size;
    vec2 c1 = (min(b + 1.0, size - 1.0) + 0.5) / size;
    vec4 t00 = texture(u_live, c0);
    vec4 t10 = texture(u_live, vec2(c1.x, c0.y));
    vec4 t01 = texture(u_live, vec2(c0.x, c1.y));
    vec4 t11 = texture(u_live, c1);
    float key = plane_key(p, n);
    vec4 w = vec4((1.0 - f.x) * (1.0 - f.y), f.x * (1.0 - f.y), (1.0 - f.x) * f.y, f.x * f.y);
    // only the texels of the pixel's own plane; none (a feature thinner than a reduced
    // texel): all four, as plain bilinear interpolation would
    vec4 own = w * step(abs(vec4(t00.a, t10.a, t01.a, t11.a) - key), vec4(LIVE_KEY_TOLERANCE));
    float sum = own.x + own.y + own.z + own.w;
    w = sum > 0.0 ? own / sum : w;
    delta += w.x * t00.rgb + w.y * t10.rgb + w.z * t01.rgb + w.w * t11.rgb;
#elif N_LIGHTS > 0 && defined LAYER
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
#if defined N_DIMMED && N_DIMMED > 0
        delta += u_dimmed_gain[0] * texture(u_dimmed0, uv).rgb;
#if N_DIMMED > 1
        delta += u_dimmed_gain[1] * texture(u_dimmed1, uv).rgb;
#endif
#endif
    }
#if defined CACHED_CG
    if (layer == 2) {
        delta += texture(u_cached_cg, uv).rgb;
#if defined N_DIMMED_CG && N_DIMMED_CG > 0
        delta += u_dimmed_cg_gain[0] * texture(u_dimmed_cg0, uv).rgb;
#if N_DIMMED_CG > 1
        delta += u_dimmed_cg_gain[1] * texture(u_dimmed_cg1, uv).rgb;
#endif
#endif
    }
#endif
    return forward3(m, u_tone * e + delta);
}
