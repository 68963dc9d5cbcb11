// The depth pre-pass of the forward path: the clip position of forward.glsl (the same
// surface_vertex.glsl), no colour, so the shading pass can test for equality. A separate
// program with no colour output and no varyings: the rasteriser runs only its depth test.
#if defined VERTEX_SHADER
#include "surface_vertex.glsl"
void main() { gl_Position = clip_position(); }
#endif
#if defined FRAGMENT_SHADER
void main() {}
#endif
