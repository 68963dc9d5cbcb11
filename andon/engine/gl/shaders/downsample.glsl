// Box downsampling of the glare layer (codes) by 2^LEVELS in one pass, never mixing the two
// eyes (the eye width is a multiple of 2^LEVELS: the engine pads it). Each tap is one
// filtered fetch at the corner shared by four texels — their exact mean — so a 2^k block
// takes 4^(k-1) fetches (the source is filtered LINEAR).
#include "fullscreen.glsl"
#if defined FRAGMENT_SHADER
uniform sampler2D u_source;
out vec4 o_color;
void main() {
    const int SIDE = 1 << (LEVELS - 1);  // 2×2 blocks a side
    vec2 texel = 1.0 / vec2(textureSize(u_source, 0));
    vec2 corner = floor(gl_FragCoord.xy) * float(2 * SIDE);  // the block's first texel
    vec3 s = vec3(0.0);
    for (int j = 0; j < SIDE; ++j)
        for (int i = 0; i < SIDE; ++i)
            s += texture(u_source, (corner + vec2(2 * i + 1, 2 * j + 1)) * texel).rgb;
    o_color = vec4(s / float(SIDE * SIDE), 1.0);
}
#endif
