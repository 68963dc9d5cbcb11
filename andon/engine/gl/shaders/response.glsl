// Illuminance–RGB models per material and channel (andon/engine/response.py).
//
// Without table models (no HAS_TABLE) linear and power curves are evaluated analytically:
//   u_response[(m*3 + k)*2 + 0] = (kind, gain|scale, offset, exponent)
//   u_response[(m*3 + k)*2 + 1] = (saturation lux, black level, max code, -)
// With any table model every channel goes through lookup tables instead, with no branch
// per kind (on a software rasteriser divergent branches cost both sides):
//   forward: row m*3+k of u_lut, sampled with linear filtering at u = (E / e_max)^warp
//            (exact for linear and power curves, whose tables are linear in u);
//   inverse: row m*3+k of u_inverse holds f⁻¹ at the 256 integer codes — exact, since a
//            captured pixel is an integer code.
//   u_response[(m*3 + k)*2 + 0] = (-, -, -, warp);  [.. + 1] = (e_max, -, -, -)

uniform vec4 u_response[N_MAT * 6];
#if defined HAS_TABLE
uniform sampler2D u_lut;       // (LUT_SIZE, 3·N_MAT) forward tables, codes
uniform sampler2D u_inverse;   // (256, 3·N_MAT) f⁻¹ at integer codes, lux
#endif

float response_forward(int m, int k, float e) {
    vec4 a = u_response[(m * 3 + k) * 2];
    vec4 b = u_response[(m * 3 + k) * 2 + 1];
#if defined HAS_TABLE
    float u = pow(clamp(e / b.x, 0.0, 1.0), a.w);
    float x = (u * float(LUT_SIZE - 1) + 0.5) / float(LUT_SIZE);
    float y = (float(m * 3 + k) + 0.5) / float(N_MAT * 3);
    return texture(u_lut, vec2(x, y)).r;
#else
    if (e >= b.x) return b.z;
    return clamp(a.z + a.y * pow(max(e, 0.0), a.w), b.y, b.z);
#endif
}

float response_inverse(int m, int k, float c) {
#if defined HAS_TABLE
    return texelFetch(u_inverse, ivec2(int(clamp(c, 0.0, 255.0) + 0.5), m * 3 + k), 0).r;
#else
    vec4 a = u_response[(m * 3 + k) * 2];
    vec4 b = u_response[(m * 3 + k) * 2 + 1];
    return clamp(pow(max(c - a.z, 0.0) / a.y, 1.0 / a.w), 0.0, b.x);
#endif
}

vec3 forward3(int m, vec3 e) {
    return vec3(response_forward(m, 0, e.r), response_forward(m, 1, e.g), response_forward(m, 2, e.b));
}

vec3 inverse3(int m, vec3 c) {
    return vec3(response_inverse(m, 0, c.r), response_inverse(m, 1, c.g), response_inverse(m, 2, c.b));
}
