// Box downsampling of the glare layer (codes) by 2^LEVELS in one pass, never mixing the two
// eyes (the eye width is a multiple of 2^LEVELS: the engine pads it). Each tap is one
// filtered fetch at the corner shared by four texels — their exact mean — so a 2^k block
// takes 4^(k-1) fetches (the source is filtered LINEAR). The layer holds this frame's codes
// only in each view's cleared rectangle (u_lit: x0, y0, x1, y1 in this pass's texels,
// aligned to its blocks); outside it, whatever an earlier frame left, read as zero.
#include "fullscreen.glsl"
#if defined FRAGMENT_SHADER
uniform sampler2D u_source;
uniform vec4 u_lit[VIEWS];
uniform int u_eye_width;         // one eye's width in this pass's texels
out vec4 o_color;
void main() {
    const int SIDE = 1 << (LEVELS - 1);  // 2×2 blocks a side
    vec2 texel = 1.0 / vec2(textureSize(u_source, 0));
    vec2 corner = floor(gl_FragCoord.xy) * float(2 * SIDE);  // the block's first texel
    vec3 s = vec3(0.0);
    for (int j = 0; j < SIDE; ++j)
        for (int i = 0; i < SIDE; ++i)
            s += texture(u_source, (corner + vec2(2 * i + 1, 2 * j + 1)) * texel).rgb;
    vec4 lit = u_lit[min(int(gl_FragCoord.x) / u_eye_width, VIEWS - 1)];
    bool inside = all(greaterThanEqual(gl_FragCoord.xy, lit.xy)) &&
                  all(lessThan(gl_FragCoord.xy, lit.zw));
    o_color = vec4(inside ? s / float(SIDE * SIDE) : vec3(0.0), 1.0);
}
#endif
