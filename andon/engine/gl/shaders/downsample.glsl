// 2×2 box downsampling of the glare layer (codes), never mixing the two eyes: the eye
// width is even at every level (the engine pads it).
#include "fullscreen.glsl"
#if defined FRAGMENT_SHADER
uniform sampler2D u_source;
out vec4 o_color;
void main() {
    ivec2 p = ivec2(gl_FragCoord.xy) * 2;
    vec3 s = texelFetch(u_source, p, 0).rgb + texelFetch(u_source, p + ivec2(1, 0), 0).rgb
           + texelFetch(u_source, p + ivec2(0, 1), 0).rgb + texelFetch(u_source, p + ivec2(1, 1), 0).rgb;
    o_color = vec4(0.25 * s, 1.0);
}
#endif
