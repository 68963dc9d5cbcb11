// The depth pre-pass of the forward path: the clip position of forward.glsl (both
// `invariant`, the same expression), no colour, so the shading pass can test for equality.
// A separate program because llvmpipe runs both sides of every branch: a shading program
// told by a uniform to skip its work would still do it.
#if defined VERTEX_SHADER
in vec3 in_position;
uniform mat4 u_clip_from_anchor;
invariant gl_Position;
void main() { gl_Position = u_clip_from_anchor * vec4(in_position, 1.0); }
#endif
#if defined FRAGMENT_SHADER
void main() {}
#endif
