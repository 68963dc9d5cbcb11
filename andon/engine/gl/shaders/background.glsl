// Forward shading of the pixels no surface covers (layer 0, the default material): one
// triangle at the far plane, drawn where the depth buffer still holds its cleared 1.0.
#if defined VERTEX_SHADER
void main() {
    vec2 p = vec2((gl_VertexID << 1) & 2, gl_VertexID & 2);
    gl_Position = vec4(p * 2.0 - 1.0, 1.0, 1.0);
}
#endif

#if defined FRAGMENT_SHADER
#include "response.glsl"
#include "pixel.glsl"
uniform sampler2D u_captured;
uniform float u_inv_exposure;
uniform vec3 u_tone;
uniform int u_default_material;
uniform float u_output_scale;   // 1/255 into an 8-bit target, 1 into a float one
layout(location = 0) out vec4 o_color;

void main() {
    vec3 captured = at_pixel(u_captured).rgb * 255.0;
    Curves m = material_curves(u_default_material);
    vec3 relit = forward3(m, u_tone * (inverse3(m, captured) * u_inv_exposure));
    o_color = vec4(relit * u_output_scale, 1.0);
}
#endif
