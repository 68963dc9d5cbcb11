// Forward shading of the surface model or the CG objects (LAYER 1 or 2): each fragment is
// shaded where it is rasterised (shade.glsl), after a depth pre-pass has left only the
// nearest surface to pass an equality depth test (both include surface_vertex.glsl), so no
// hidden fragment is shaded and no G-buffer is written or read.
// The material's curves come as flat varyings, looked up once per vertex. Draws are split
// by material kind so table lookups exist only in the draw of the table materials
// (HAS_TABLE): llvmpipe runs both sides of a branch wherever a block's pixels differ.
//
// Output: relit codes × u_output_scale (1/255 into an 8-bit target, 1 into a float one). In
// a glare frame too the surfaces write only these: the composite adds the glare to them.

#if defined VERTEX_SHADER
#include "response.glsl"
#include "surface_vertex.glsl"
out vec3 v_position;
flat out vec3 v_normal;
out vec2 v_uv;
flat out int v_object;
flat out vec4 v_curve_a[3];
flat out vec4 v_curve_b[3];

void main() {
    gl_Position = clip_position();
    v_position = in_position + u_anchor_to_origin;
    v_normal = in_normal;
    v_uv = in_uv;
    v_object = int(in_ids.z + 0.5);
    Curves c = material_curves(int(in_ids.y + 0.5));
    v_curve_a = c.a;
    v_curve_b = c.b;
}
#endif

#if defined FRAGMENT_SHADER
#include "shade.glsl"
#include "pixel.glsl"
in vec3 v_position;
flat in vec3 v_normal;
in vec2 v_uv;
flat in int v_object;
flat in vec4 v_curve_a[3];
flat in vec4 v_curve_b[3];

uniform sampler2D u_captured;   // both eyes' captured RGB, side by side
uniform float u_inv_exposure;   // 1 / this view's exposure
uniform float u_output_scale;

layout(location = 0) out vec4 o_color;

void main() {
    vec3 captured = vec3(0.0);
#if LAYER == 1
    captured = at_pixel(u_captured).rgb * 255.0;
#endif
    Curves m;
    m.a = v_curve_a;
    m.b = v_curve_b;
    vec3 relit = shade(m, LAYER, captured, u_inv_exposure, v_position, v_normal, v_uv, v_object);
    o_color = vec4(relit * u_output_scale, 1.0);
}
#endif
