// Emitter shells: an exact sphere per emitter, ray-cast in the fragment shader over a
// proxy cube, so its silhouette, normal and depth match the float64 reference's analytic
// sphere; with MESH, the emitter's shell mesh instead, rasterised with its vertex normals
// interpolated (as the reference interpolates them at its ray hits). Writes the same
// G-buffer as gbuffer.glsl with layer 3; FORWARD shades it instead (shade.glsl, codes ×
// u_output_scale), and with GLARE_LAYER writes its codes to the glare layer too.

#if defined VERTEX_SHADER
uniform vec4 u_sphere;        // centre relative to the frame origin, radius (the mesh's scale)
uniform mat4 u_clip_from_origin;
out vec3 v_position;
#if defined MESH
in vec3 in_position;          // the mesh in its own frame, centred on the light
in vec3 in_normal;            // unit vertex normals (a uniform scale keeps them)
out vec3 v_normal;
#else
in vec3 in_corner;            // unit cube corner in [-1, 1]^3
#endif

void main() {
#if defined MESH
    v_position = u_sphere.xyz + in_position * u_sphere.w;
    v_normal = in_normal;
#else
    // a cube of half-size 1.01·R encloses the sphere: every pixel it covers is a candidate
    v_position = u_sphere.xyz + in_corner * u_sphere.w * 1.01;
#endif
    gl_Position = u_clip_from_origin * vec4(v_position, 1.0);
}
#endif

#if defined FRAGMENT_SHADER
in vec3 v_position;
#if defined MESH
in vec3 v_normal;
#else
uniform vec4 u_sphere;
uniform vec3 u_eye;           // camera position relative to the frame origin
uniform vec3 u_forward;       // camera +z (optical axis), world axes
uniform vec2 u_depth;         // (near, far) of the projection
#endif
uniform float u_material;
uniform float u_slot;         // the emitter's light slot

#if defined FORWARD
#define LAYER 3
#include "shade.glsl"
uniform float u_output_scale;
layout(location = 0) out vec4 o_color;
#if defined GLARE_LAYER
layout(location = 1) out vec4 o_layer;  // the glare layer: the shells' own codes
#endif
#else
layout(location = 0) out vec4 g_position;
layout(location = 1) out vec4 g_normal;
layout(location = 2) out vec4 g_extra;
#endif

void main() {
#if defined MESH
    vec3 p = v_position;
    vec3 normal = normalize(v_normal);
#else
    vec3 d = normalize(v_position - u_eye);
    vec3 c = u_sphere.xyz - u_eye;
    float b = dot(d, c);
    float disc = b * b - (dot(c, c) - u_sphere.w * u_sphere.w);
    if (disc < 0.0) discard;
    float root = sqrt(disc);
    float t = b - root > 0.0 ? b - root : b + root;
    if (t <= 0.0) discard;
    vec3 p = u_eye + t * d;
    float z = dot(p - u_eye, u_forward);
    float n = u_depth.x, f = u_depth.y;
    float ndc = (f + n) / (f - n) - 2.0 * f * n / ((f - n) * z);
    gl_FragDepth = clamp(0.5 * ndc + 0.5, 0.0, 1.0);
    vec3 normal = normalize(p - u_sphere.xyz);
#endif
#if defined FORWARD
    vec3 relit = shade(material_curves(int(u_material + 0.5)), 3, vec3(0.0), 1.0, p, normal,
                       vec2(0.0), int(u_slot + 0.5));
    o_color = vec4(relit * u_output_scale, 1.0);
#if defined GLARE_LAYER
    o_layer = vec4(relit, 1.0);
#endif
#else
    g_position = vec4(p, 3.0);
    g_normal = vec4(normal, u_material);
    g_extra = vec4(0.0, 0.0, u_slot, 0.0);
#endif
}
#endif
