// Reading a texture at this fragment's own pixel (textures the size of the frame, NEAREST
// filtering): a filtered fetch at the texel centre reads the same texel as texelFetch, and
// llvmpipe serves it about three times faster (texelFetch of 8-bit texels takes a slow path).
vec4 at_pixel(sampler2D t) {
    return texture(t, gl_FragCoord.xy / vec2(textureSize(t, 0)));
}
