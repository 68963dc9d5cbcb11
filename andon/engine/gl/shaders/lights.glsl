// The illuminance a light adds at a point (DESIGN.md §1), as andon/engine/reference.py:
//   E = color · V · I(ω) · max(0, N·ω) / max(d², r²)
// Seven vec4 per light slot i, positions relative to the frame origin:
//   0 (position, radius)        1 (color, intensity cd | IES scale)
//   2 (axis, kind)              3 (basis x, cos inner)      4 (basis y, cos outer)
//   5 (IES layer | -1, transparency, first shadow tile | -1, shadow kind)
//   6 (shadow far, spot tan(half fov), shadow near (perspective tiles), shadow tile texels)
// kind: 0 point, 1 spot, 2 emitter. shadow kind: 1 spot tile, 2 cube (6 tiles),
// 3 dual paraboloid (2 tiles).

#if N_LIGHTS > 0
uniform vec4 u_lights[N_LIGHTS * 7];

// Each slot's light kind, shadow kind (0 none) and IES use (0 none, 1, 2 axially symmetric:
// no azimuth to compute, 3 axially symmetric with few polar angles: the file's own
// piecewise-linear curve in θ compiled in as IES_F<slot>(θ), no texture), fixed when the
// program is built (SLOT_KINDS, SLOT_SHADOWS, SLOT_IES: comma lists): with the loops
// unrolled the branches on them fold away, which matters on a software rasteriser that
// runs both sides of every branch. Without them the values are read from u_lights per pixel.
#if defined SLOT_KINDS
const int SLOT_KIND[N_LIGHTS] = int[N_LIGHTS](SLOT_KINDS);
const int SLOT_SHADOW[N_LIGHTS] = int[N_LIGHTS](SLOT_SHADOWS);
const int SLOT_IES_USE[N_LIGHTS] = int[N_LIGHTS](SLOT_IES);
#define KIND_OF(i) SLOT_KIND[i]
#define SHADOW_OF(i) SLOT_SHADOW[i]
#define IES_OF(i) SLOT_IES_USE[i]
#else
#define KIND_OF(i) int(u_lights[(i) * 7 + 2].w)
#define SHADOW_OF(i) (u_lights[(i) * 7 + 5].z >= 0.0 ? int(u_lights[(i) * 7 + 5].w) : 0)
#define IES_OF(i) (u_lights[(i) * 7 + 5].x >= 0.0 ? 1 : 0)
#endif
#if defined HAS_IES
uniform sampler2DArray u_ies;     // (n_theta, n_psi) per layer, θ ∈ [0, π], ψ ∈ [0, 2π)
uniform vec2 u_ies_size;
#endif
#if defined HAS_SHADOWS
uniform sampler2DShadow u_shadow; // the atlas of square tiles
uniform vec4 u_atlas;             // (columns, tile size, atlas width, atlas height)

// The window depth a perspective tile (near n, far f, shadows.py) stores for a point at
// distance `axial` along the tile's forward axis; 0 (lit) at or before the near plane.
float window_depth(float axial, float n, float f) {
    return f * (1.0 - n / max(axial, n)) / (f - n);
}

// a light's tiles may use only `res` × `res` texels of their cells (while it moves)
vec2 tile_uv(float tile, vec2 st, float res) {
    float cols = u_atlas.x;
    vec2 cell = vec2(mod(tile, cols), floor(tile / cols));
    // keep the 2×2 filter footprint inside the tile
    vec2 texel = clamp((st * 0.5 + 0.5) * res, vec2(0.5), vec2(res - 0.5));
    return (cell * u_atlas.y + texel) / u_atlas.zw;
}

// `dist`: |p − lp|, which the caller has
float visibility(int i, vec3 p, vec3 n, vec3 lp, float dist) {
    vec4 s = u_lights[i * 7 + 5];
    vec4 z = u_lights[i * 7 + 6];
    // the size of one shadow texel at this distance sets the normal offset and bias
    float texel = dist * (SHADOW_OF(i) == 1 ? 2.0 * z.y : (SHADOW_OF(i) == 2 ? 2.0 : 4.0)) / z.w;
    vec3 q = p + n * (1.5 * texel);
    vec3 d = q - lp;
    float len = length(d);
    vec3 dir = d / max(len, 1e-30);
    float near_len = len - 0.5 * texel;  // compared half a texel nearer the light
    float ref = near_len / z.x;          // paraboloid tiles: distance / far
    float tile = s.z;
    int kind = SHADOW_OF(i);
    vec2 st;
    if (kind == 1) {
        vec3 ax = u_lights[i * 7 + 2].xyz;
        float fz = max(dot(dir, ax), 1e-6);
        st = vec2(dot(dir, u_lights[i * 7 + 3].xyz), dot(dir, u_lights[i * 7 + 4].xyz)) / (fz * z.y);
        if (any(greaterThan(abs(st), vec2(1.0)))) return 0.0;  // outside the spot's map
        ref = window_depth(fz * near_len, z.z, z.x);
    } else if (kind == 2) {
        // the face of the major axis, (right, up) / forward of that face (CUBE_FACES in
        // shadows.py), written out: on a software rasteriser an indexed constant costs more
        vec3 a = abs(dir);
        float face;
        if (a.x >= a.y && a.x >= a.z) {
            face = dir.x >= 0.0 ? 0.0 : 1.0;
            st = vec2(dir.x >= 0.0 ? dir.y : -dir.y, dir.z) / a.x;
        } else if (a.y >= a.z) {
            face = dir.y >= 0.0 ? 2.0 : 3.0;
            st = vec2(dir.y >= 0.0 ? -dir.x : dir.x, dir.z) / a.y;
        } else {
            face = dir.z >= 0.0 ? 4.0 : 5.0;
            st = vec2(dir.x, dir.z >= 0.0 ? dir.y : -dir.y) / a.z;
        }
        tile += face;
        ref = window_depth(max(a.x, max(a.y, a.z)) * near_len, z.z, z.x);
    } else {
        vec3 ax = u_lights[i * 7 + 2].xyz;
        vec3 bx = u_lights[i * 7 + 3].xyz;
        vec3 by = u_lights[i * 7 + 4].xyz;
        float fz = dot(dir, ax);
        if (fz < 0.0) { tile += 1.0; fz = -fz; by = -by; }
        st = vec2(dot(dir, bx), dot(dir, by)) / (1.0 + fz);
    }
    return texture(u_shadow, vec3(tile_uv(tile, st, z.w), clamp(ref, 0.0, 1.0)));
}
#endif

float light_intensity(int i, vec3 dir) {
    vec4 c = u_lights[i * 7 + 1];
    vec4 a = u_lights[i * 7 + 2];
    float intensity = c.w;
#if defined HAS_IES
    float layer = u_lights[i * 7 + 5].x;
    if (IES_OF(i) > 0) {
        vec3 local = vec3(dot(dir, u_lights[i * 7 + 3].xyz), dot(dir, u_lights[i * 7 + 4].xyz),
                          dot(dir, a.xyz));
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
        }
    }
#endif
    if (KIND_OF(i) == 1) {  // spot cone: smoothstep in cos α between the outer and inner cones
        float cos_in = u_lights[i * 7 + 3].w, cos_out = u_lights[i * 7 + 4].w;
        float ca = dot(dir, a.xyz);
        if (cos_in - cos_out > 1e-12) {
            float x = clamp((ca - cos_out) / (cos_in - cos_out), 0.0, 1.0);
            intensity *= x * x * (3.0 - 2.0 * x);
        } else {
            intensity *= ca >= cos_out ? 1.0 : 0.0;
        }
    }
    return intensity;
}

// What light slot i adds at p (relative to the frame origin) with unit normal n; `own` is
// the light slot whose shell this pixel is (-1 otherwise): lit from inside, unshadowed.
vec3 light_term(int i, vec3 p, vec3 n, int own) {
    vec4 pr = u_lights[i * 7];
    vec3 v = pr.xyz - p;
    float d2 = dot(v, v);
    float d = sqrt(d2);
    bool inside = i == own;
    vec3 nn = inside ? -n : n;
    vec3 w = d > 0.0 ? v / d : nn;
    float cosi = dot(nn, w);
    if (cosi <= 0.0) return vec3(0.0);
    float e = light_intensity(i, -w) * cosi / max(d2, pr.w * pr.w);
    if (e <= 0.0) return vec3(0.0);
    vec4 s = u_lights[i * 7 + 5];
    if (!inside) {
        if (KIND_OF(i) == 2) e *= s.y;
#if defined HAS_SHADOWS
        if (SHADOW_OF(i) > 0 && d > pr.w) e *= visibility(i, p, n, pr.xyz, d);
#endif
    }
    return e * u_lights[i * 7 + 1].rgb;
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
