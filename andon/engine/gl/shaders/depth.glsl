// The depth pre-pass of the forward path: the clip position of forward.glsl (the same
// surface_vertex.glsl), no colour, so the shading pass can test for equality. A separate
// program because llvmpipe runs both sides of every branch: a shading program told by a
// uniform to skip its work would still do it.
#if defined VERTEX_SHADER
#include "surface_vertex.glsl"
void main() { gl_Position = clip_position(); }
#endif
#if defined FRAGMENT_SHADER
void main() {}
#endif
