// The null pipeline of `andon bench`: the captured frame copied to the output unchanged.
#include "fullscreen.glsl"
#if defined FRAGMENT_SHADER
#include "pixel.glsl"
uniform sampler2D u_captured;
out vec4 o_color;
void main() { o_color = vec4(at_pixel(u_captured).rgb, 1.0); }
#endif
