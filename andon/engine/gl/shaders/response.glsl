// Illuminance–RGB models per material and channel (andon/engine/response.py):
// linear and power curves analytically (exact), tables through their float32 lookup tables
// with exact linear interpolation between two fetched texels.
//
// u_response[(m*3 + k)*2 + 0] = (kind, gain|scale, offset, exponent|warp)
// u_response[(m*3 + k)*2 + 1] = (saturation lux, black level, max code, first LUT row)
// kind: 0 linear, 1 power (analytic), 2 table (LUT rows: forward, inverse)

uniform vec4 u_response[N_MAT * 6];
#if defined HAS_TABLE
uniform sampler2D u_lut;
const int LUT_LAST = LUT_SIZE - 1;

float lut_lookup(int row, float u) {
    float x = clamp(u, 0.0, 1.0) * float(LUT_LAST);
    int i = min(int(x), LUT_LAST - 1);
    float f = x - float(i);
    float a = texelFetch(u_lut, ivec2(i, row), 0).r;
    float b = texelFetch(u_lut, ivec2(i + 1, row), 0).r;
    return mix(a, b, f);
}
#endif

float response_forward(int m, int k, float e) {
    vec4 a = u_response[(m * 3 + k) * 2];
    vec4 b = u_response[(m * 3 + k) * 2 + 1];
    if (e >= b.x) return b.z;
#if defined HAS_TABLE
    if (a.x > 1.5) return lut_lookup(int(b.w), pow(clamp(e / b.x, 0.0, 1.0), a.w));
#endif
    return clamp(a.z + a.y * pow(max(e, 0.0), a.w), b.y, b.z);
}

float response_inverse(int m, int k, float c) {
    vec4 a = u_response[(m * 3 + k) * 2];
    vec4 b = u_response[(m * 3 + k) * 2 + 1];
#if defined HAS_TABLE
    if (a.x > 1.5) return lut_lookup(int(b.w) + 1, c / 255.0);
#endif
    return clamp(pow(max(c - a.z, 0.0) / a.y, 1.0 / a.w), 0.0, b.x);
}

vec3 forward3(int m, vec3 e) {
    return vec3(response_forward(m, 0, e.r), response_forward(m, 1, e.g), response_forward(m, 2, e.b));
}

vec3 inverse3(int m, vec3 c) {
    return vec3(response_inverse(m, 0, c.r), response_inverse(m, 1, c.g), response_inverse(m, 2, c.b));
}
