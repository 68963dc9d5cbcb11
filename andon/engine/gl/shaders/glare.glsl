// Glare: one pass of the separable normalised Gaussian over the glare layer (codes), taps
// outside the eye's own half of the side-by-side image count as zero (light blurred past
// the border is lost, as in the reference). COMPOSITE adds strength · blur to the 8-bit
// frame's codes, reading each pixel of the frame it writes (a texture barrier before:
// GlContext.texture_barrier). The codes it adds to are rounded to integers: every curve
// clamps to [0, 255], so the 8-bit frame holds the relit codes but for that rounding, which
// moves a final code by at most one (docs/engine.md).
// Texels are read with texture() at their centres through NEAREST sampling (glare_pass.py
// binds a NEAREST sampler where a texture is LINEAR for another pass): the texel texelFetch
// would read, and cheaper on llvmpipe (pixel.glsl).

#include "fullscreen.glsl"

#if defined FRAGMENT_SHADER
uniform sampler2D u_source;      // the layer to blur (codes), at this pass's resolution
uniform vec2 u_direction;        // (1, 0) or (0, 1)
uniform float u_weights[TAPS];   // weights for offsets 0..TAPS-1, symmetric
uniform int u_eye_width;         // one eye's width at this pass's resolution
#if defined COMPOSITE
uniform sampler2D u_frame;       // the 8-bit frame, full resolution
uniform sampler2D u_blurred;     // the blurred layer (possibly at lower resolution)
uniform float u_strength;
uniform vec2 u_blur_scale;       // blurred texture size / full size
uniform int u_low_eye_width;     // one eye's width in the blurred texture
#endif
out vec4 o_color;

void main() {
#if defined COMPOSITE
    ivec2 px = ivec2(gl_FragCoord.xy);
    vec2 at = gl_FragCoord.xy / vec2(textureSize(u_frame, 0));
    vec3 relit = texture(u_frame, at).rgb * 255.0;
    vec2 size = vec2(textureSize(u_blurred, 0));
    vec3 glare;
    if (u_blur_scale.x >= 1.0) {
        glare = texture(u_blurred, gl_FragCoord.xy / size).rgb;
    } else {
        // bilinear upsampling within the eye's half of the layer
        float eye = float(px.x / u_eye_width);
        float w = float(u_low_eye_width);
        vec2 p = gl_FragCoord.xy * u_blur_scale;
        p.x = clamp(p.x, eye * w + 0.5, (eye + 1.0) * w - 0.5);
        glare = texture(u_blurred, p / size).rgb;
    }
    o_color = vec4(clamp(relit + u_strength * glare, 0.0, 255.0) / 255.0, 1.0);
#else
    ivec2 px = ivec2(gl_FragCoord.xy);
    ivec2 size = textureSize(u_source, 0);
    int eye0 = (px.x / u_eye_width) * u_eye_width;
    int lo = u_direction.x > 0.5 ? eye0 : 0;
    int hi = u_direction.x > 0.5 ? eye0 + u_eye_width - 1 : size.y - 1;
    int axis = u_direction.x > 0.5 ? px.x : px.y;
    vec2 centre = gl_FragCoord.xy / vec2(size);  // this texel's centre
    vec2 step = u_direction / vec2(size);         // one texel along the axis
    vec3 sum = texture(u_source, centre).rgb * u_weights[0];
    for (int k = 1; k < TAPS; ++k) {
        if (axis + k <= hi) sum += texture(u_source, centre + float(k) * step).rgb * u_weights[k];
        if (axis - k >= lo) sum += texture(u_source, centre - float(k) * step).rgb * u_weights[k];
    }
    o_color = vec4(sum, 1.0);
#endif
}
#endif
