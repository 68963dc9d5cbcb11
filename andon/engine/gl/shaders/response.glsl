// Illuminance–RGB models per material and channel (andon/engine/response.py).
//
// Two vec4 per channel, u_response[(m*3 + k)*2 + {0, 1}]:
//   linear, power: (kind 0|1, gain|scale, offset, exponent), (saturation lux, black, max code, -)
//   table:         (kind 2, -, -, warp),                     (e_max, black, max code, row)
// Linear and power curves are evaluated in closed form (exact, and on a software rasteriser
// cheaper than a filtered fetch). Only table channels use lookup tables, so a scene pays
// for tables only on the pixels of its table materials (branches are coherent there):
//   forward: row `row` of u_lut, linear between its two entries around u = (E / e_max)^warp;
//   inverse: row `row` of u_inverse holds f⁻¹ at the 256 integer codes — exact, since a
//            captured pixel is an integer code (read with NEAREST filtering at the texel's
//            centre: the texel texelFetch would read, faster on llvmpipe).
// A material whose channels are all tables of few knots has both compiled in instead
// (TABLE_F0..2, TABLE_I0..2: scene_gpu.py), no lookup.
// A material's six vec4 travel as a `Curves` value: the deferred pass looks them up by the
// G-buffer's material index, the forward passes receive them as flat varyings.

uniform vec4 u_response[N_MAT * 6];
#if defined HAS_TABLE
uniform sampler2D u_lut;       // (LUT_SIZE, N_TABLE_ROWS) forward tables, codes
uniform sampler2D u_inverse;   // (256, N_TABLE_ROWS) f⁻¹ at integer codes, lux
#endif

struct Curves {
    vec4 a[3];
    vec4 b[3];
};

Curves material_curves(int m) {
    Curves c;
    for (int k = 0; k < 3; ++k) {
        c.a[k] = u_response[(m * 3 + k) * 2];
        c.b[k] = u_response[(m * 3 + k) * 2 + 1];
    }
    return c;
}

// ONLY_TABLES: every channel of every material drawn is a table (no closed forms compiled)
float curve_forward(vec4 a, vec4 b, float e) {
#if defined HAS_TABLE
#if !defined ONLY_TABLES
    if (a.x == 2.0) {
#endif
        // linear between two entries read at their centres with NEAREST filtering: on
        // llvmpipe two such reads cost far less than one filtered fetch of a 2D texture
        float x = pow(clamp(e / b.x, 0.0, 1.0), a.w) * float(LUT_SIZE - 1);
        float i = min(floor(x), float(LUT_SIZE - 2));
        float v = (b.w + 0.5) / float(N_TABLE_ROWS);
        float lo = texture(u_lut, vec2((i + 0.5) / float(LUT_SIZE), v)).r;
        float hi = texture(u_lut, vec2((i + 1.5) / float(LUT_SIZE), v)).r;
        return mix(lo, hi, x - i);
#if !defined ONLY_TABLES
    }
#endif
#endif
#if !defined ONLY_TABLES
    if (e >= b.x) return b.z;
    return clamp(a.z + a.y * pow(max(e, 0.0), a.w), b.y, b.z);
#endif
}

float curve_inverse(vec4 a, vec4 b, float c) {
#if defined HAS_TABLE
#if !defined ONLY_TABLES
    if (a.x == 2.0)
#endif
        return texture(u_inverse, vec2((floor(clamp(c, 0.0, 255.0) + 0.5) + 0.5) / 256.0,
                                       (b.w + 0.5) / float(N_TABLE_ROWS))).r;
#endif
#if !defined ONLY_TABLES
    return clamp(pow(max(c - a.z, 0.0) / a.y, 1.0 / a.w), 0.0, b.x);
#endif
}

vec3 forward3(Curves m, vec3 e) {
#if defined TABLE_F0
    // a draw of one material whose channels are tables of few knots: its curves compiled in
    // (scene_gpu.py), exactly piecewise linear, no lookup
    return vec3(TABLE_F0(e.r), TABLE_F1(e.g), TABLE_F2(e.b));
#else
    return vec3(curve_forward(m.a[0], m.b[0], e.r), curve_forward(m.a[1], m.b[1], e.g),
                curve_forward(m.a[2], m.b[2], e.b));
#endif
}

vec3 inverse3(Curves m, vec3 c) {
#if defined TABLE_I0
    // the inverse of TABLE_F0..2, compiled in as they are (at the integer code, as the
    // tables' inverse rows are read)
    vec3 k = floor(clamp(c, 0.0, 255.0) + 0.5);
    return vec3(TABLE_I0(k.r), TABLE_I1(k.g), TABLE_I2(k.b));
#else
    return vec3(curve_inverse(m.a[0], m.b[0], c.r), curve_inverse(m.a[1], m.b[1], c.g),
                curve_inverse(m.a[2], m.b[2], c.b));
#endif
}
