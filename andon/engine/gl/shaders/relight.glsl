// The deferred relighting pass over both eyes side by side: the G-buffer read per pixel and
// shaded by shade.glsl (the forward passes shade while rasterising instead; GpuSettings).

#include "fullscreen.glsl"

#if defined FRAGMENT_SHADER
#include "shade.glsl"
#include "pixel.glsl"

uniform sampler2D u_captured;   // both eyes' captured RGB, side by side, row 0 = image top
uniform sampler2D u_g0;         // position (relative to the frame origin), layer
uniform sampler2D u_g1;         // normal, material
uniform sampler2D u_g2;         // lightmap uv, object
uniform int u_default_material;
uniform int u_eye_width;
uniform float u_inv_exposure[N_VIEWS];  // 1 / each view's exposure (f⁻¹(c) / exposure)

layout(location = 0) out vec4 o_color;  // the 8-bit frame (codes / 255)
#if defined GLARE
layout(location = 1) out vec4 o_glare;  // the glare layer: the shells' codes, 0 elsewhere
#endif

void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    vec3 captured = at_pixel(u_captured).rgb * 255.0;
    vec4 g0 = at_pixel(u_g0);
    int layer = int(g0.w + 0.5);
    float inv_exposure = u_inv_exposure[min(px.x / u_eye_width, N_VIEWS - 1)];
    vec3 relit;
    if (layer == 0) {
        relit = shade(material_curves(u_default_material), 0, captured, inv_exposure, vec3(0.0),
                      vec3(0.0), vec2(0.0), 0);
    } else {
        vec4 g1 = at_pixel(u_g1);
        vec4 g2 = at_pixel(u_g2);
        relit = shade(material_curves(int(g1.w + 0.5)), layer, captured, inv_exposure, g0.xyz,
                      g1.xyz, g2.xy, int(g2.z + 0.5));
    }
    o_color = vec4(relit / 255.0, 1.0);
#if defined GLARE
    o_glare = vec4(layer == 3 ? relit : vec3(0.0), 1.0);
#endif
}
#endif
