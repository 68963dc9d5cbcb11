// Shadow maps. Perspective tiles (spots and the six faces of a cube map) take
// `u_clip_from_origin` and keep the rasteriser's window depth (no fragment work, so depth is
// tested early); dual-paraboloid tiles (PARABOLOID) map directions with the paraboloid of
// the hemisphere about `u_axis` and write the distance from the light over `u_far`.

#if defined VERTEX_SHADER
in vec3 in_position;            // metres, relative to the scene anchor
uniform vec3 u_anchor_to_origin;
uniform mat4 u_clip_from_origin;
uniform vec3 u_light;           // light position relative to the frame origin
uniform vec3 u_basis_x;
uniform vec3 u_basis_y;
uniform vec3 u_axis;            // hemisphere axis (PARABOLOID)
uniform float u_far;
out vec3 v_position;

void main() {
    v_position = in_position + u_anchor_to_origin;
#if defined PARABOLOID
    vec3 d = v_position - u_light;
    float len = max(length(d), 1e-9);
    vec3 p = vec3(dot(d, u_basis_x), dot(d, u_basis_y), dot(d, u_axis)) / len;
    // vertices behind the hemisphere are pushed out of the clip volume by w < 0
    gl_Position = vec4(p.xy, len / u_far * (1.0 + p.z), 1.0 + p.z);
#else
    gl_Position = u_clip_from_origin * vec4(v_position, 1.0);
#endif
}
#endif

#if defined FRAGMENT_SHADER
in vec3 v_position;
uniform vec3 u_light;
uniform vec3 u_axis;
uniform float u_far;

void main() {
#if defined PARABOLOID
    vec3 d = v_position - u_light;
    if (dot(d, u_axis) < 0.0) discard;
    gl_FragDepth = clamp(length(d) / u_far, 0.0, 1.0);
#endif
}
#endif
