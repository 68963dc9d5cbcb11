// The illuminance a light adds at a point (DESIGN.md §1), as andon/engine/reference.py:
//   E = color · V · I(ω) · max(0, N·ω) / max(d², r²)
// LIGHT_ROWS vec4 per light slot i (engine.py LIGHT_ROWS), positions relative to the frame
// origin:
//   0 (position, radius)        1 (color, intensity cd | IES scale)
//   2 (axis, kind)              3 (basis x, 1 / radius²)    4 (basis y, cos outer)
//   5 (IES layer | -1, transparency, first shadow tile | -1, shadow kind)
//   6 (depth_a, depth_b, texel_k, st_scale)        the shadow slot's receiver constants
//   7 (cone slope | 0, half_res, lo, hi)            (shadows.py ShadowSlot.receiver_constants)
// kind: 0 point, 1 spot, 2 emitter. shadow kind: 1 spot tile, 2 cube (6 tiles),
// 3 dual paraboloid (2 tiles). Whatever depends on the light alone is worked out on the CPU:
// on a software rasteriser each operation on uniforms costs as much as one on pixels.

#define LIGHT_ROWS 8

#if N_LIGHTS > 0
uniform vec4 u_lights[N_LIGHTS * LIGHT_ROWS];

// Each slot's light kind, shadow kind (0 none) and IES use (0 none, 1, 2 axially symmetric:
// no azimuth to compute, 3 axially symmetric with few polar angles: the file's own
// piecewise-linear curve in θ compiled in as IES_F<slot>(θ), no texture), fixed when the
// program is built (SLOT_KINDS, SLOT_SHADOWS, SLOT_IES: comma lists): with the loops
// unrolled the branches on them fold away, so no code exists for the kinds a slot is not.
// Without them the values are read from u_lights per pixel.
#if defined SLOT_KINDS
const int SLOT_KIND[N_LIGHTS] = int[N_LIGHTS](SLOT_KINDS);
const int SLOT_SHADOW[N_LIGHTS] = int[N_LIGHTS](SLOT_SHADOWS);
const int SLOT_IES_USE[N_LIGHTS] = int[N_LIGHTS](SLOT_IES);
#define KIND_OF(i) SLOT_KIND[i]
#define SHADOW_OF(i) SLOT_SHADOW[i]
#define IES_OF(i) SLOT_IES_USE[i]
#if defined SLOT_SHADOW_MOVING
// slots whose tiles are in the moving lights' texture (shadows.py) rather than the atlas
const int SLOT_MOVING[N_LIGHTS] = int[N_LIGHTS](SLOT_SHADOW_MOVING);
#define MOVING_OF(i) (SLOT_MOVING[i] != 0)
#endif
#else
#define KIND_OF(i) int(u_lights[(i) * LIGHT_ROWS + 2].w)
#define SHADOW_OF(i) (u_lights[(i) * LIGHT_ROWS + 5].z >= 0.0 ? int(u_lights[(i) * LIGHT_ROWS + 5].w) : 0)
#define IES_OF(i) (u_lights[(i) * LIGHT_ROWS + 5].x >= 0.0 ? 1 : 0)
#endif
#if defined HAS_IES
uniform sampler2DArray u_ies;     // (n_theta, n_psi) per layer, θ ∈ [0, π], ψ ∈ [0, 2π)
uniform vec2 u_ies_size;
#endif
#if defined HAS_SHADOWS
uniform sampler2DShadow u_shadow; // the atlas of square tiles
uniform vec4 u_atlas;             // (columns, 1 / columns, 1 / rows, 0)
#if defined MOVING_OF
uniform sampler2DShadow u_shadow_moving;  // the moving lights' tiles, side by side
uniform vec4 u_atlas_moving;              // its layout, as u_atlas
#endif

// Visibility of light slot i from a receiver with unit normal n at v = light − receiver
// (`dist`: |v|, which the caller has). The receiver is moved 1.5 shadow texels along its
// normal and compared half a texel nearer the light (texels at its distance), with hardware
// 2×2 filtering. Only ratios of the unnormalised direction are taken: one reciprocal a pixel.
float visibility(int i, vec3 v, vec3 n, float dist) {
    vec4 c = u_lights[i * LIGHT_ROWS + 6];
    vec4 f = u_lights[i * LIGHT_ROWS + 7];
    vec3 d = n * (1.5 * c.z * dist) - v;  // from the light to the offset receiver
    float tile = u_lights[i * LIGHT_ROWS + 5].z;
    int kind = SHADOW_OF(i);
    vec2 st;
    float ref;
    if (kind == 1) {
        float axial = max(dot(d, u_lights[i * LIGHT_ROWS + 2].xyz), 1e-6 * dist);
        float r = 1.0 / axial;
        st = vec2(dot(d, u_lights[i * LIGHT_ROWS + 3].xyz),
                  dot(d, u_lights[i * LIGHT_ROWS + 4].xyz)) * (r * c.w);
        if (any(greaterThan(abs(st), vec2(1.0)))) return 0.0;  // outside the spot's map
        ref = c.x - c.y * r;
    } else if (kind == 2) {
        // the face of the major axis and its (right, up) (CUBE_FACES in shadows.py),
        // written as selects: the face changes from pixel to pixel within a block, where
        // a software rasteriser would run every branch anyway
        vec3 a = abs(d);
        bool xm = a.x >= a.y && a.x >= a.z;
        bool ym = a.y >= a.z;
        float axial = xm ? a.x : (ym ? a.y : a.z);
        vec2 num = xm ? vec2(d.x >= 0.0 ? d.y : -d.y, d.z)
                      : (ym ? vec2(d.y >= 0.0 ? -d.x : d.x, d.z)
                            : vec2(d.x, d.z >= 0.0 ? d.y : -d.y));
        tile += xm ? (d.x >= 0.0 ? 0.0 : 1.0)
                   : (ym ? (d.y >= 0.0 ? 2.0 : 3.0) : (d.z >= 0.0 ? 4.0 : 5.0));
        float r = 1.0 / axial;
        st = num * r;
        ref = c.x - c.y * r;
    } else {
        vec3 ax = u_lights[i * LIGHT_ROWS + 2].xyz;
        vec3 bx = u_lights[i * LIGHT_ROWS + 3].xyz;
        vec3 by = u_lights[i * LIGHT_ROWS + 4].xyz;
        float len = length(d);
        vec3 dir = d / max(len, 1e-30);
        ref = (len - 0.5 * c.z * dist) * c.x;
        float fz = dot(dir, ax);
        if (fz < 0.0) { tile += 1.0; fz = -fz; by = -by; }
        st = vec2(dot(dir, bx), dot(dir, by)) / (1.0 + fz);
    }
    // the tile's cell, and the 2×2 filter footprint kept inside the tile's texels
    vec4 atlas = u_atlas;
#if defined MOVING_OF
    if (MOVING_OF(i)) atlas = u_atlas_moving;  // a constant per slot once written out
#endif
    float row = floor((tile + 0.5) * atlas.y);
    vec2 cell = vec2(tile - atlas.x * row, row);
    vec2 uv = (cell + clamp(st * f.y + f.y, vec2(f.z), vec2(f.w))) * atlas.yz;
#if defined MOVING_OF
    // a constant per slot once the light loop is written out: one fetch is left
    if (MOVING_OF(i)) return texture(u_shadow_moving, vec3(uv, clamp(ref, 0.0, 1.0)));
#endif
    return texture(u_shadow, vec3(uv, clamp(ref, 0.0, 1.0)));
}
#endif

float light_intensity(int i, vec3 dir) {
    vec4 c = u_lights[i * LIGHT_ROWS + 1];
    vec4 a = u_lights[i * LIGHT_ROWS + 2];
    float intensity = c.w;
#if defined HAS_IES
    float layer = u_lights[i * LIGHT_ROWS + 5].x;
    if (IES_OF(i) > 0) {
        vec3 local = vec3(dot(dir, u_lights[i * LIGHT_ROWS + 3].xyz),
                          dot(dir, u_lights[i * LIGHT_ROWS + 4].xyz), dot(dir, a.xyz));
        float theta = acos(clamp(local.z, -1.0, 1.0));
#if defined IES_CURVE
        if (IES_OF(i) == 3) {
            intensity *= IES_CURVE(i, theta);
        } else
#endif
        {
            // 2: axially symmetric (type C, one horizontal plane): ψ does not matter
            float psi = IES_OF(i) == 2 ? 0.0 : atan(local.y, local.x);
            vec2 uv = vec2((theta / 3.14159265358979 * (u_ies_size.x - 1.0) + 0.5) / u_ies_size.x,
                           psi / 6.28318530717959 + 0.5 / u_ies_size.y);
            intensity *= texture(u_ies, vec3(uv, layer)).r;
#if defined IES_CUT
            intensity *= IES_CUT(i, theta);  // dark outside the file's polar range, exactly
#endif
        }
    }
#endif
    if (KIND_OF(i) == 1) {  // spot cone: smoothstep in cos α between the outer and inner cones
        float cos_out = u_lights[i * LIGHT_ROWS + 4].w;
        float slope = u_lights[i * LIGHT_ROWS + 7].x;  // 1 / (cos inner − cos outer), 0: hard
        float ca = dot(dir, a.xyz);
        float x = clamp((ca - cos_out) * slope, 0.0, 1.0);
        intensity *= slope > 0.0 ? x * x * (3.0 - 2.0 * x) : (ca >= cos_out ? 1.0 : 0.0);
    }
    return intensity;
}

// What light slot i adds at p (relative to the frame origin) with unit normal n; `own` is
// the light slot whose shell this pixel is (-1 otherwise): lit from inside, unshadowed.
vec3 light_term(int i, vec3 p, vec3 n, int own) {
    vec4 pr = u_lights[i * LIGHT_ROWS];
    vec3 v = pr.xyz - p;
    float d2 = dot(v, v);
    float d = sqrt(d2);
    float inv = 1.0 / d;  // infinite at the light itself, where w falls back to the normal
    bool inside = i == own;
    vec3 nn = inside ? -n : n;
    vec3 w = d > 0.0 ? v * inv : nn;
    float cosi = dot(nn, w);
    if (cosi <= 0.0) return vec3(0.0);
    // / max(d², r²), as min(1 / d², 1 / r²): one division a pixel
    float e = light_intensity(i, -w) * cosi * min(inv * inv, u_lights[i * LIGHT_ROWS + 3].w);
    if (e <= 0.0) return vec3(0.0);
    vec4 s = u_lights[i * LIGHT_ROWS + 5];
    if (!inside) {
        if (KIND_OF(i) == 2) e *= s.y;
#if defined HAS_SHADOWS
        if (SHADOW_OF(i) > 0 && d > pr.w) e *= visibility(i, v, n, d);
#endif
    }
    return e * u_lights[i * LIGHT_ROWS + 1].rgb;
}

// Σ over the first `count` slots: all of them, or (real surfaces) only the first N_LIVE,
// those the illuminance map does not hold — slots are ordered so.
vec3 lights_illuminance(vec3 p, vec3 n, int own, int count) {
    vec3 sum = vec3(0.0);
    for (int i = 0; i < count; ++i) sum += light_term(i, p, n, own);
    return sum;
}

#if defined FIXED_COUNT
// The same over FIXED_COUNT slots written out one by one, so that each slot's kind is a
// constant and the code of the kinds it is not is never built (a compiler does not unroll
// a loop this large). SLOT_MASK (reach.py) leaves out the first eight slots whose bit is
// clear: lights that add nothing to the triangles of this draw.
#if !defined SLOT_MASK
#define SLOT_MASK 255
#endif
vec3 lights_fixed(vec3 p, vec3 n, int own) {
    vec3 sum = vec3(0.0);
#if FIXED_COUNT > 0 && (SLOT_MASK & 1) != 0
    sum += light_term(0, p, n, own);
#endif
#if FIXED_COUNT > 1 && (SLOT_MASK & 2) != 0
    sum += light_term(1, p, n, own);
#endif
#if FIXED_COUNT > 2 && (SLOT_MASK & 4) != 0
    sum += light_term(2, p, n, own);
#endif
#if FIXED_COUNT > 3 && (SLOT_MASK & 8) != 0
    sum += light_term(3, p, n, own);
#endif
#if FIXED_COUNT > 4 && (SLOT_MASK & 16) != 0
    sum += light_term(4, p, n, own);
#endif
#if FIXED_COUNT > 5 && (SLOT_MASK & 32) != 0
    sum += light_term(5, p, n, own);
#endif
#if FIXED_COUNT > 6 && (SLOT_MASK & 64) != 0
    sum += light_term(6, p, n, own);
#endif
#if FIXED_COUNT > 7 && (SLOT_MASK & 128) != 0
    sum += light_term(7, p, n, own);
#endif
#if FIXED_COUNT > 8
    for (int i = 8; i < FIXED_COUNT; ++i) sum += light_term(i, p, n, own);
#endif
    return sum;
}
#endif
#endif
