// The null pipeline of `andon bench`: the captured frame copied to the output unchanged.
#include "fullscreen.glsl"
#if defined FRAGMENT_SHADER
uniform sampler2D u_captured;
out vec4 o_color;
void main() { o_color = vec4(texelFetch(u_captured, ivec2(gl_FragCoord.xy), 0).rgb, 1.0); }
#endif
