/*
 * The native token step of COMAT's beam search. token_step (at the end; exported as comat_<level>_token_step)
 * runs one new token per row through the whole model: embeddings, every block, the final norm and the decoder,
 * its linear layers on the BLAS the caller passes (kernels/__init__.py: the reference sgemm_ interface). Its core, first below, is the incremental attention: one layer, one new token
 * per row.
 *
 * The planner's rows are grouped: group g (one agent of one request) holds rows g*R .. g*R + R - 1, and while a
 * step's action and reward tokens are generated every beam is expanded into E consecutive rows. A row attends,
 * in one softmax, to keys from three places:
 *   - the prefix of its group (history + current observation), encoded once and shared by the group's rows;
 *   - the completed search steps of its beam (row / E), shared by the beam's expansions;
 *   - while expanding, its own tokens of the current step.
 * The new token's key and value are written first (a token attends to itself). Keys with bias -inf are masked.
 *
 * Every tensor but the biases holds the model's dtype, fp32 or bf16 (`bf16` = 1): keys and values come out of
 * the model's qkv projection, so a bf16 cache loses nothing and halves the memory the search streams through.
 * Arithmetic is fp32 (bf16 outputs rounded to nearest even). Head size: a multiple of 16, at most MAX_HEAD_DIM.
 *
 * Layouts. Prefix and beam keys are stored in tiles of BLOCK positions (see tile_at): a tile is scored for
 * several query rows at once (the group's rows for the prefix, a beam's expansions for its keys), one vector
 * product per key dimension; capacities are multiples of BLOCK and scores past the filled positions are never
 * used. Expansion keys (a few positions per row) and all values are position-major.
 *   prefix:    pk, pv (G, H, cap_p, hd), pbias (G, cap_p) fp32, t0 <= cap_p positions
 *   beams:     bk, bv (rows / E, H, cap_b, hd), bbias (cap_b) fp32, nb positions
 *   expansion: ek, ev (rows, H, cap_e, hd), ebias (cap_e) fp32, ne positions
 *   qkv (rows, 3, H, hd) and out (rows, H, hd)
 *
 * Each row's arithmetic runs in the same order whatever the block or the batch it is in: a row's result
 * depends on its own inputs only, so a plan does not depend on what shares its batch. No allocation, no shared
 * state, no threads: callers may run calls on disjoint buffers in parallel (ctypes releases the GIL).
 */

#include <math.h>
#include <stdint.h>
#include <string.h>

#define BLOCK 16 /* positions per prefix score block */
#define QUERIES 8 /* rows per prefix product */
#define MAX_KEYS 1024 /* per part */
#define MAX_HEAD_DIM 128
#define SCORES (3 * MAX_KEYS) /* one row's scores: prefix, beam and expansion parts side by side */

#define INLINE static inline __attribute__((always_inline))

/* The library holds this file compiled once per CPU level (kernels/build.py: x86-64-v4, v3 and the baseline on
 * x86-64), each with its entry points named comat_<variant>_<name>; dispatch.c says which levels the running CPU
 * can execute, and the Python binding calls the best one. */
#ifndef COMAT_VARIANT
#define COMAT_VARIANT base
#endif
#define COMAT_PASTE(a, b, c) a##b##c
#define COMAT_NAME(variant, name) COMAT_PASTE(comat_, variant, _##name)
#define API(name) COMAT_NAME(COMAT_VARIANT, name)

/* GCC/Clang vector extensions: sixteen floats are one AVX-512 register (two AVX or four SSE/NEON registers
 * elsewhere); the narrower ones serve the horizontal sums. */
typedef float v16 __attribute__((vector_size(64)));
typedef float v8 __attribute__((vector_size(32)));
typedef float v4 __attribute__((vector_size(16)));
typedef uint32_t u32x16 __attribute__((vector_size(64)));
typedef int32_t i32x16 __attribute__((vector_size(64)));
typedef uint16_t u16x16 __attribute__((vector_size(32)));

INLINE v16 splat16(float x) { return (v16){x, x, x, x, x, x, x, x, x, x, x, x, x, x, x, x}; }

/* Element i of a tensor of the model's dtype, as fp32 (bf16 widens exactly). */
INLINE float ld1(const void *p, int64_t i, int bf16) {
    if (bf16) {
        uint32_t bits = (uint32_t)((const uint16_t *)p)[i] << 16;
        float f;
        memcpy(&f, &bits, sizeof f);
        return f;
    }
    return ((const float *)p)[i];
}

INLINE uint16_t bf16_round(float f) {
    uint32_t bits;
    memcpy(&bits, &f, sizeof bits);
    if ((bits & 0x7fffffffu) > 0x7f800000u) return (uint16_t)((bits >> 16) | 0x40u); /* NaN stays NaN */
    bits += 0x7fffu + ((bits >> 16) & 1u);
    return (uint16_t)(bits >> 16);
}


/* Copy n elements of the model's dtype (a key or value into the cache): no conversion. */
INLINE void copy_elems(void *dst, int64_t to, const void *src, int64_t from, int n, int bf16) {
    if (bf16) {
        uint16_t *d = (uint16_t *)dst + to;
        const uint16_t *s = (const uint16_t *)src + from;
        for (int i = 0; i < n; i++) d[i] = s[i];
    } else {
        float *d = (float *)dst + to;
        const float *s = (const float *)src + from;
        for (int i = 0; i < n; i++) d[i] = s[i];
    }
}

/* Element `from` of src to element `to` of dst (the model's dtype). */
INLINE void copy_elem(void *dst, int64_t to, const void *src, int64_t from, int bf16) {
    if (bf16)
        ((uint16_t *)dst)[to] = ((const uint16_t *)src)[from];
    else
        ((float *)dst)[to] = ((const float *)src)[from];
}

/* Cephes' single-precision exp, written once for floats and for vectors of them: x (at least -87) is split into
 * z ln2 + r, z rounded to nearest by the 1.5 * 2^23 trick (floorf would not vectorize without -ffast-math), and
 * exp(r) is the polynomial p; the caller scales p by 2^z. */
#define EXP_REDUCE(x, z, r)                                                                                        \
    z = ((x) * 1.44269504088896341f + 12582912.0f) - 12582912.0f;                                                  \
    r = ((x) - z * 0.693359375f) + z * 2.12194440e-4f
#define EXP_POLY(p, r)                                                                                             \
    p = p * r + 1.3981999507e-3f;                                                                                  \
    p = p * r + 8.3334519073e-3f;                                                                                  \
    p = p * r + 4.1665795894e-2f;                                                                                  \
    p = p * r + 1.6666665459e-1f;                                                                                  \
    p = p * r + 5.0000001201e-1f;                                                                                  \
    p = p * r * r + r + 1.0f
#define EXP_P0 1.9875691500e-4f

/* exp(x) for x <= 0 (about 1 ulp); vectorizable, unlike libm's expf. */
static inline float exp_nonpositive(float x) {
    x = x < -87.0f ? -87.0f : x;
    float z, r, p = EXP_P0;
    EXP_REDUCE(x, z, r);
    EXP_POLY(p, r);
    uint32_t bits = (uint32_t)((int32_t)z + 127) << 23;
    float s;
    memcpy(&s, &bits, sizeof s);
    return p * s;
}

/* ldN: N elements of the model's dtype at i as fp32 (bf16 widens exactly); ldfN / stfN: N floats. VT is the
 * N-float vector, HT and WT the 16- and 32-bit integer vectors of N lanes. */
#define LOADERS(N, VT, HT, WT)                                                                                     \
    INLINE VT ld##N(const void *p, int64_t i, int bf16) {                                                          \
        VT f;                                                                                                      \
        if (bf16) {                                                                                                \
            HT h;                                                                                                  \
            memcpy(&h, (const uint16_t *)p + i, sizeof h);                                                         \
            const WT w = __builtin_convertvector(h, WT) << 16;                                                     \
            memcpy(&f, &w, sizeof f);                                                                              \
        } else {                                                                                                   \
            memcpy(&f, (const float *)p + i, sizeof f);                                                            \
        }                                                                                                          \
        return f;                                                                                                  \
    }                                                                                                              \
    INLINE VT ldf##N(const float *p) {                                                                             \
        VT f;                                                                                                      \
        memcpy(&f, p, sizeof f);                                                                                   \
        return f;                                                                                                  \
    }                                                                                                              \
    INLINE void stf##N(float *p, VT v) { memcpy(p, &v, sizeof v); }

LOADERS(16, v16, u16x16, u32x16)

/* x86-64-v3 (AVX2): the attention's loops below in 8-lane vectors, 4 rows a pass, whose accumulators and loads
 * fit its 16 registers (the 16-lane loops' 8 rows need 32 of them there). Each lane does the same arithmetic in
 * the same order as in the 16-lane loops, so the results are the same bit for bit (docs/planner.md). */
#if defined(__AVX2__) && !defined(__AVX512F__)
#define NARROW 1
#define NR 4
typedef uint16_t u16x8 __attribute__((vector_size(16)));
typedef uint32_t u32x8 __attribute__((vector_size(32)));
typedef int32_t i32x8 __attribute__((vector_size(32)));

LOADERS(8, v8, u16x8, u32x8)
INLINE v8 splat8(float x) { return (v8){x, x, x, x, x, x, x, x}; }
#else
#define NARROW 0
#endif

/*
 * Keys are stored in tiles of BLOCK positions: within a (row, head) region of cap * hd elements, key dimension
 * i of position t is at (t / BLOCK) * BLOCK * hd + i * BLOCK + t % BLOCK. Scoring a tile for a query is then
 * hd vector products with no horizontal sum, and a new key is written into one tile.
 */
INLINE int64_t tile_at(int t, int i, int hd) { return (int64_t)(t / BLOCK) * BLOCK * hd + (int64_t)i * BLOCK + t % BLOCK; }

/* s[j][0..n) = q[j] . key[t] + bias[t] for the QUERIES rows of a block over the tiled keys at `at` that they
 * share (the prefix: each key vector is loaded once for all rows), whole tiles. */
#if !NARROW
INLINE void score_tiles(float (*s)[SCORES], int off, float (*q)[MAX_HEAD_DIM], const void *keys, int64_t at,
                        const float *bias, int n, const int hd, const int bf16) {
    for (int t = 0; t < n; t += BLOCK) {
        v16 a[QUERIES];
        const v16 b = ldf16(bias + t);
        for (int j = 0; j < QUERIES; j++) a[j] = b;
        const int64_t tile = at + (int64_t)t * hd;
        for (int i = 0; i < hd; i++) {
            const v16 k = ld16(keys, tile + (int64_t)i * BLOCK, bf16);
            for (int j = 0; j < QUERIES; j++) a[j] += splat16(q[j][i]) * k;
        }
        for (int j = 0; j < QUERIES; j++) stf16(&s[j][off + t], a[j]);
    }
}
#else
INLINE void score_tiles(float (*s)[SCORES], int off, float (*q)[MAX_HEAD_DIM], const void *keys, int64_t at,
                        const float *bias, int n, const int hd, const int bf16) {
    for (int j0 = 0; j0 < QUERIES; j0 += NR)
        for (int t = 0; t < n; t += BLOCK) {
            v8 a[NR][2];
            const v8 b0 = ldf8(bias + t), b1 = ldf8(bias + t + 8);
            for (int j = 0; j < NR; j++) a[j][0] = b0, a[j][1] = b1;
            const int64_t tile = at + (int64_t)t * hd;
            for (int i = 0; i < hd; i++) {
                const int64_t k = tile + (int64_t)i * BLOCK;
                const v8 k0 = ld8(keys, k, bf16), k1 = ld8(keys, k + 8, bf16);
                for (int j = 0; j < NR; j++) {
                    const v8 qi = splat8(q[j0 + j][i]);
                    a[j][0] += qi * k0;
                    a[j][1] += qi * k1;
                }
            }
            for (int j = 0; j < NR; j++) stf8(&s[j0 + j][off + t], a[j][0]), stf8(&s[j0 + j][off + t + 8], a[j][1]);
        }
}
#endif

INLINE float hsum16(v16 v) {
    const v8 a = __builtin_shufflevector(v, v, 0, 1, 2, 3, 4, 5, 6, 7) +
                 __builtin_shufflevector(v, v, 8, 9, 10, 11, 12, 13, 14, 15);
    const v4 b = __builtin_shufflevector(a, a, 0, 1, 2, 3) + __builtin_shufflevector(a, a, 4, 5, 6, 7);
    return (b[0] + b[2]) + (b[1] + b[3]);
}

/* a < b lane by lane (all ones where true). On AVX2 the comparison is made on the 8-lane halves: GCC otherwise
 * assembles a 16-lane mask element by element. */
INLINE i32x16 lt16(v16 a, v16 b) {
#if NARROW
    const v8 a0 = __builtin_shufflevector(a, a, 0, 1, 2, 3, 4, 5, 6, 7);
    const v8 a1 = __builtin_shufflevector(a, a, 8, 9, 10, 11, 12, 13, 14, 15);
    const v8 b0 = __builtin_shufflevector(b, b, 0, 1, 2, 3, 4, 5, 6, 7);
    const v8 b1 = __builtin_shufflevector(b, b, 8, 9, 10, 11, 12, 13, 14, 15);
    const i32x8 m0 = a0 < b0, m1 = a1 < b1;
    return __builtin_shufflevector(m0, m1, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
#else
    return a < b;
#endif
}

INLINE v16 select16(i32x16 mask, v16 a, v16 b) { /* mask ? a : b, lane by lane */
    return (v16)(((i32x16)a & mask) | ((i32x16)b & ~mask));
}

/* exp_nonpositive on sixteen lanes (the same reduction and polynomial). */
INLINE v16 exp16(v16 x) {
    x = select16(lt16(x, splat16(-87.0f)), splat16(-87.0f), x);
    v16 z, r, p = splat16(EXP_P0);
    EXP_REDUCE(x, z, r);
    EXP_POLY(p, r);
    const i32x16 bits = (__builtin_convertvector(z, i32x16) + 127) << 23;
    return p * (v16)bits;
}

/* The exact GELU, 0.5 x (1 + erf(x / sqrt 2)), on sixteen lanes. erfc is Numerical Recipes' Chebyshev fit
 * (fractional error below 1.2e-7 for every argument), so the result is within about 1 ulp of torch's. */
INLINE v16 gelu16(v16 x) {
    const v16 z = select16(lt16(x, splat16(0.0f)), -x, x) * 0.70710678118654752440f;
    const v16 t = 1.0f / (1.0f + 0.5f * z);
    v16 p = splat16(0.17087277f);
    p = p * t - 0.82215223f;
    p = p * t + 1.48851587f;
    p = p * t - 1.13520398f;
    p = p * t + 0.27886807f;
    p = p * t - 0.18628806f;
    p = p * t + 0.09678418f;
    p = p * t + 0.37409196f;
    p = p * t + 1.00002368f;
    p = p * t - 1.26551223f;
    const v16 erfc = t * exp16(p - z * z);
    return 0.5f * x * select16(lt16(x, splat16(0.0f)), erfc, 2.0f - erfc);
}

/* Sixteen lanes rounded to bf16 and returned as the floats they now are (NaN kept). */
INLINE v16 round_bf16(v16 v) {
    u32x16 bits;
    memcpy(&bits, &v, sizeof bits);
    const i32x16 nan = (bits & 0x7fffffffu) > 0x7f800000u;
    const u32x16 rounded = (bits + 0x7fffu + ((bits >> 16) & 1u)) & 0xffff0000u;
    const u32x16 r = ((u32x16)nan & (bits | 0x400000u)) | (~(u32x16)nan & rounded);
    v16 f;
    memcpy(&f, &r, sizeof f);
    return f;
}

/* Store sixteen lanes in the model's dtype. */
INLINE void st16(void *dst, int64_t i, v16 v, const int bf16) {
    if (bf16) {
        u32x16 bits;
        const v16 r = round_bf16(v);
        memcpy(&bits, &r, sizeof bits);
        const u16x16 h = __builtin_convertvector(bits >> 16, u16x16);
        memcpy((uint16_t *)dst + i, &h, sizeof h);
    } else {
        memcpy((float *)dst + i, &v, sizeof v);
    }
}

/* dst[0..n) = src[0..n) (fp32), stored in the model's dtype. */
INLINE void store(void *dst, int64_t at, const float *src, int n, int bf16) {
    if (bf16) {
        int i = 0;
        for (; i + 16 <= n; i += 16) st16(dst, at + i, ldf16(src + i), 1);
        for (; i < n; i++) ((uint16_t *)dst)[at + i] = bf16_round(src[i]);
    } else {
        memcpy((float *)dst + at, src, (size_t)n * sizeof(float));
    }
}

INLINE float max_of(const float *s, int n, float m) {
#pragma omp simd reduction(max : m)
    for (int t = 0; t < n; t++) m = s[t] > m ? s[t] : m;
    return m;
}

/* Scores -> unnormalized weights exp(s - m) in place (masked: exactly 0); returns their sum. */
INLINE float exp_weights(float *s, int n, float m) {
    float sum = 0.0f;
#pragma omp simd reduction(+ : sum)
    for (int t = 0; t < n; t++) {
        const float e = exp_nonpositive(s[t] - m);
        const float w = s[t] == -INFINITY ? 0.0f : e;
        s[t] = w;
        sum += w;
    }
    return sum;
}

/* acc[j] += sum_t w[j][t] * values[t] for nq rows over n position-major values (n, hd) at `at`. */
#if !NARROW
INLINE void add_values(const int nq, float (*acc)[MAX_HEAD_DIM], float (*w)[SCORES], int off, const void *values,
                       int64_t at, int n, const int hd, const int bf16) {
    for (int c0 = 0; c0 < hd; c0 += 32) { /* two vectors of 16 per row at a time */
        const int nc = hd - c0 >= 32 ? 2 : 1;
        v16 a[QUERIES][2];
        for (int j = 0; j < nq; j++)
            for (int c = 0; c < nc; c++) a[j][c] = ldf16(acc[j] + c0 + 16 * c);
        for (int t = 0; t < n; t++) {
            const int64_t v = at + (int64_t)t * hd + c0;
            for (int c = 0; c < nc; c++) {
                const v16 y = ld16(values, v + 16 * c, bf16);
                for (int j = 0; j < nq; j++) a[j][c] += splat16(w[j][off + t]) * y;
            }
        }
        for (int j = 0; j < nq; j++)
            for (int c = 0; c < nc; c++) stf16(acc[j] + c0 + 16 * c, a[j][c]);
    }
}
#else
INLINE void add_values_pass(const int nr, float (*acc)[MAX_HEAD_DIM], float (*w)[SCORES], int off,
                            const void *values, int64_t at, int n, const int hd, const int bf16) {
    for (int c0 = 0; c0 < hd; c0 += 16) {
        v8 a[NR][2];
        for (int j = 0; j < nr; j++) a[j][0] = ldf8(acc[j] + c0), a[j][1] = ldf8(acc[j] + c0 + 8);
        for (int t = 0; t < n; t++) {
            const int64_t v = at + (int64_t)t * hd + c0;
            const v8 y0 = ld8(values, v, bf16), y1 = ld8(values, v + 8, bf16);
            for (int j = 0; j < nr; j++) {
                const v8 wj = splat8(w[j][off + t]);
                a[j][0] += wj * y0;
                a[j][1] += wj * y1;
            }
        }
        for (int j = 0; j < nr; j++) stf8(acc[j] + c0, a[j][0]), stf8(acc[j] + c0 + 8, a[j][1]);
    }
}

INLINE void add_values(const int nq, float (*acc)[MAX_HEAD_DIM], float (*w)[SCORES], int off, const void *values,
                       int64_t at, int n, const int hd, const int bf16) {
    int j0 = 0; /* whole passes (a constant row count keeps the accumulators in registers), then row by row */
    for (; j0 + NR <= nq; j0 += NR) add_values_pass(NR, acc + j0, w + j0, off, values, at, n, hd, bf16);
    for (; j0 < nq; j0++) add_values_pass(1, acc + j0, w + j0, off, values, at, n, hd, bf16);
}
#endif

typedef struct {
    int heads, hd, expand, bf16;
    const void *qkv;
    void *out;
    const void *pk, *pv;
    const float *pbias;
    int t0, cap_p;
    void *bk, *bv;
    const float *bbias;
    int nb, cap_b;
    void *ek, *ev;
    const float *ebias;
    int ne, cap_e;
    float scale;
} Step;

/* Scratch of one block of rows (on the caller's stack): queries, scores, outputs. */
typedef struct {
    float q[QUERIES][MAX_HEAD_DIM], acc[QUERIES][MAX_HEAD_DIM], sc[QUERIES][SCORES];
} Scratch;

/* Row j's keys at offset at[j] (rows of one beam share them): s[j][0..n) = q[j] . key[t] + bias[t] over tiled
 * keys, whole tiles; every row is its own dependency chain, so a block of rows keeps the FMA units busy. */
#if !NARROW
INLINE void score_tiles_rows(float (*s)[SCORES], int off, float (*q)[MAX_HEAD_DIM], const void *keys,
                             const int64_t *at, const float *bias, int n, const int hd, const int bf16) {
    for (int t = 0; t < n; t += BLOCK) {
        v16 acc[QUERIES];
        const v16 b = ldf16(bias + t);
        for (int j = 0; j < QUERIES; j++) acc[j] = b;
        for (int i = 0; i < hd; i++)
            for (int j = 0; j < QUERIES; j++)
                acc[j] += splat16(q[j][i]) * ld16(keys, at[j] + (int64_t)t * hd + (int64_t)i * BLOCK, bf16);
        for (int j = 0; j < QUERIES; j++) stf16(&s[j][off + t], acc[j]);
    }
}
#else
INLINE void score_tiles_rows(float (*s)[SCORES], int off, float (*q)[MAX_HEAD_DIM], const void *keys,
                             const int64_t *at, const float *bias, int n, const int hd, const int bf16) {
    for (int j0 = 0; j0 < QUERIES; j0 += NR)
        for (int t = 0; t < n; t += BLOCK) {
            v8 acc[NR][2];
            const v8 b0 = ldf8(bias + t), b1 = ldf8(bias + t + 8);
            for (int j = 0; j < NR; j++) acc[j][0] = b0, acc[j][1] = b1;
            for (int i = 0; i < hd; i++)
                for (int j = 0; j < NR; j++) {
                    const int64_t k = at[j0 + j] + (int64_t)t * hd + (int64_t)i * BLOCK;
                    const v8 qi = splat8(q[j0 + j][i]);
                    acc[j][0] += qi * ld8(keys, k, bf16);
                    acc[j][1] += qi * ld8(keys, k + 8, bf16);
                }
            for (int j = 0; j < NR; j++)
                stf8(&s[j0 + j][off + t], acc[j][0]), stf8(&s[j0 + j][off + t + 8], acc[j][1]);
        }
}
#endif

/* The same over position-major keys (n, hd) for nq rows (the expansion part and the received context: a few
 * positions each). */
INLINE void score_positions(const int nq, float (*s)[SCORES], int off, float (*q)[MAX_HEAD_DIM], const void *keys,
                            const int64_t *at, const float *bias, int n, const int hd, const int bf16) {
    for (int t = 0; t < n; t++)
        for (int j = 0; j < nq; j++) {
            const int64_t k = at[j] + (int64_t)t * hd;
            v16 acc = ldf16(q[j]) * ld16(keys, k, bf16);
            for (int c = 16; c < hd; c += 16) acc += ldf16(q[j] + c) * ld16(keys, k + c, bf16);
            s[j][off + t] = hsum16(acc) + bias[t];
        }
}

/* acc[j] += sum_t w[j][t] * values_j[t], row j's position-major values (n, hd) at offset at[j]. */
#if !NARROW
INLINE void add_values_rows(float (*acc)[MAX_HEAD_DIM], float (*w)[SCORES], int off, const void *values,
                            const int64_t *at, int n, const int hd, const int bf16) {
    for (int c0 = 0; c0 < hd; c0 += 32) { /* two vectors of 16 per row at a time */
        const int nc = hd - c0 >= 32 ? 2 : 1;
        v16 a[QUERIES][2];
        for (int j = 0; j < QUERIES; j++)
            for (int c = 0; c < nc; c++) a[j][c] = ldf16(acc[j] + c0 + 16 * c);
        for (int t = 0; t < n; t++)
            for (int c = 0; c < nc; c++)
                for (int j = 0; j < QUERIES; j++)
                    a[j][c] += splat16(w[j][off + t]) * ld16(values, at[j] + (int64_t)t * hd + c0 + 16 * c, bf16);
        for (int j = 0; j < QUERIES; j++)
            for (int c = 0; c < nc; c++) stf16(acc[j] + c0 + 16 * c, a[j][c]);
    }
}
#else
INLINE void add_values_rows(float (*acc)[MAX_HEAD_DIM], float (*w)[SCORES], int off, const void *values,
                            const int64_t *at, int n, const int hd, const int bf16) {
    for (int j0 = 0; j0 < QUERIES; j0 += NR)
        for (int c0 = 0; c0 < hd; c0 += 16) {
            v8 a[NR][2];
            for (int j = 0; j < NR; j++) a[j][0] = ldf8(acc[j0 + j] + c0), a[j][1] = ldf8(acc[j0 + j] + c0 + 8);
            for (int t = 0; t < n; t++)
                for (int j = 0; j < NR; j++) {
                    const int64_t v = at[j0 + j] + (int64_t)t * hd + c0;
                    const v8 wj = splat8(w[j0 + j][off + t]);
                    a[j][0] += wj * ld8(values, v, bf16);
                    a[j][1] += wj * ld8(values, v + 8, bf16);
                }
            for (int j = 0; j < NR; j++) stf8(acc[j0 + j] + c0, a[j][0]), stf8(acc[j0 + j] + c0 + 8, a[j][1]);
        }
}
#endif

/* Rows r0 .. r0 + n_q - 1 of group g, head h. The block is always QUERIES rows wide (the last row repeated:
 * computed like the others, never stored), so every loop has a constant trip count over the rows. */
INLINE void attend_block(const Step *a, Scratch *x, const int hd, const int bf16, int h, int g, int r0, int n_q) {
    float(*q_)[MAX_HEAD_DIM] = x->q, (*acc_)[MAX_HEAD_DIM] = x->acc, (*sc_)[SCORES] = x->sc;
    const int heads = a->heads, d = heads * hd, e = a->expand;
    const int64_t gh = (int64_t)g * heads + h;
    int64_t beam_at[QUERIES], exp_at[QUERIES];
    for (int j = 0; j < QUERIES; j++) {
        const int r = r0 + (j < n_q ? j : n_q - 1);
        const int64_t at = (int64_t)r * 3 * d + (int64_t)h * hd;
        for (int c = 0; c < hd; c += 16) stf16(q_[j] + c, ld16(a->qkv, at + c, bf16) * splat16(a->scale));
        beam_at[j] = ((int64_t)(r / e) * heads + h) * a->cap_b * hd;
        exp_at[j] = ((int64_t)r * heads + h) * a->cap_e * hd;
    }
    /* A row's scores side by side: prefix [0, ob) (-inf past t0 by its bias), beam [ob, oe) (-inf past nb), then
     * the expansion part: one max and one exponential pass over them all. */
    const int ob = (a->t0 + BLOCK - 1) / BLOCK * BLOCK, oe = ob + (a->nb + BLOCK - 1) / BLOCK * BLOCK, len = oe + a->ne;
    score_tiles(sc_, 0, q_, a->pk, gh * a->cap_p * hd, a->pbias + (int64_t)g * a->cap_p, a->t0, hd, bf16);
    score_tiles_rows(sc_, ob, q_, a->bk, beam_at, a->bbias, a->nb, hd, bf16);
    if (a->ne) score_positions(QUERIES, sc_, oe, q_, a->ek, exp_at, a->ebias, a->ne, hd, bf16);
    float sum[QUERIES];
    for (int j = 0; j < QUERIES; j++) {
        for (int t = ob + a->nb; t < oe; t++) sc_[j][t] = -INFINITY;
        sum[j] = exp_weights(sc_[j], len, max_of(sc_[j], len, -INFINITY));
        for (int i = 0; i < hd; i++) acc_[j][i] = 0.0f;
    }
    add_values(QUERIES, acc_, sc_, 0, a->pv, gh * a->cap_p * hd, a->t0, hd, bf16);
    add_values_rows(acc_, sc_, ob, a->bv, beam_at, a->nb, hd, bf16);
    if (a->ne) add_values_rows(acc_, sc_, oe, a->ev, exp_at, a->ne, hd, bf16);
    for (int j = 0; j < n_q; j++) {
        const float inv = 1.0f / sum[j];
        for (int i = 0; i < hd; i++) acc_[j][i] *= inv;
        store(a->out, (int64_t)(r0 + j) * d + (int64_t)h * hd, acc_[j], hd, bf16);
    }
}

/* Write row r's new key and value at the end of its beam part (key into its tile), or of its expansion part. */
INLINE void write_token(const Step *a, int r, const int hd, const int bf16, int write_exp) {
    const int heads = a->heads, d = heads * hd;
    for (int h = 0; h < heads; h++) {
        const int64_t k_at = (int64_t)r * 3 * d + d + (int64_t)h * hd;
        if (write_exp) {
            const int64_t to = (((int64_t)r * heads + h) * a->cap_e + a->ne - 1) * hd;
            copy_elems(a->ek, to, a->qkv, k_at, hd, bf16);
            copy_elems(a->ev, to, a->qkv, k_at + d, hd, bf16);
        } else { /* while writing beams, expand is 1 */
            const int64_t region = ((int64_t)r * heads + h) * a->cap_b * hd;
            for (int i = 0; i < hd; i++) copy_elem(a->bk, region + tile_at(a->nb - 1, i, hd), a->qkv, k_at + i, bf16);
            copy_elems(a->bv, region + (int64_t)(a->nb - 1) * hd, a->qkv, k_at + d, hd, bf16);
        }
    }
}

INLINE void step_rows(const Step *a, int rows, int rows_per_group, int write_exp, const int hd, const int bf16) {
    Scratch scratch;
    for (int g = 0; g < rows / rows_per_group; g++) {
        const int group_end = (g + 1) * rows_per_group;
        for (int r0 = g * rows_per_group; r0 < group_end; r0 += QUERIES) {
            const int n_q = group_end - r0 < QUERIES ? group_end - r0 : QUERIES;
            for (int j = 0; j < n_q; j++) write_token(a, r0 + j, hd, bf16, write_exp); /* only its own slots */
            for (int h = 0; h < a->heads; h++) attend_block(a, &scratch, hd, bf16, h, g, r0, n_q);
        }
    }
}

/*
 * One layer's attention for `rows` new tokens (see the layouts above). The new token goes to position nb - 1
 * of the beam part (write_exp = 0; then expand must be 1 and ne 0) or to position ne - 1 of the expansion part
 * (write_exp = 1). Returns 0, or -1 when a size is out of range (nothing is written then).
 */
int API(step_attention)(int rows, int heads, int hd, int rows_per_group, int expand, int bf16, const void *qkv,
                         void *out, const void *pk, const void *pv, const float *pbias, int t0, int cap_p, void *bk,
                         void *bv, const float *bbias, int nb, int cap_b, void *ek, void *ev, const float *ebias,
                         int ne, int cap_e, int write_exp, float scale) {
    if (hd < 16 || hd > MAX_HEAD_DIM || hd % 16 || heads < 1 || rows_per_group < 1 || expand < 1) return -1;
    if (rows % rows_per_group || rows_per_group % expand || cap_p % BLOCK || cap_b % BLOCK) return -1;
    if (cap_p > MAX_KEYS || cap_b > MAX_KEYS || cap_e > MAX_KEYS) return -1;
    if (t0 < 1 || t0 > cap_p || nb < 0 || nb > cap_b || ne < 0 || ne > cap_e) return -1;
    if (write_exp ? ne < 1 : (nb < 1 || expand != 1 || ne != 0)) return -1;
    const Step a = {heads, hd, expand, bf16, qkv, out, pk, pv, pbias, t0, cap_p, bk, bv, bbias, nb, cap_b,
                    ek, ev, ebias, ne, cap_e, scale};
    /* Constant head sizes and dtypes let the compiler keep the accumulators in registers. */
#define CASE(HD)                                                          \
    case HD:                                                              \
        if (bf16)                                                         \
            step_rows(&a, rows, rows_per_group, write_exp, HD, 1);        \
        else                                                              \
            step_rows(&a, rows, rows_per_group, write_exp, HD, 0);        \
        break;
    switch (hd) {
        CASE(16)
        CASE(32)
        CASE(64)
        default:
            if (bf16)
                step_rows(&a, rows, rows_per_group, write_exp, hd, 1);
            else
                step_rows(&a, rows, rows_per_group, write_exp, hd, 0);
    }
#undef CASE
    return 0;
}

/* One row and head of the context aggregator's attention. */
INLINE void context_row(int r, int h, int heads, int hd, int rows_per_group, int bf16, const void *qkv, void *out,
                        const void *ck, const void *cv, const float *cbias, int k, int cap_c, float scale) {
    float q[1][MAX_HEAD_DIM], acc[1][MAX_HEAD_DIM], s[1][SCORES];
    const int d = heads * hd, g = r / rows_per_group;
    const int64_t base = (int64_t)r * 3 * d + (int64_t)h * hd, gh = (int64_t)g * heads + h;
    for (int i = 0; i < hd; i++) q[0][i] = ld1(qkv, base + i, bf16) * scale;
    float self = 0.0f;
    for (int i = 0; i < hd; i++) self += q[0][i] * ld1(qkv, base + d + i, bf16);
    const int64_t at[1] = {gh * cap_c * hd};
    score_positions(1, s, 0, q, ck, at, cbias + (int64_t)g * cap_c, k, hd, bf16);
    const float m = max_of(s[0], k, self);
    const float w_self = exp_nonpositive(self - m);
    const float sum = w_self + exp_weights(s[0], k, m);
    for (int i = 0; i < hd; i++) acc[0][i] = w_self * ld1(qkv, base + 2 * d + i, bf16);
    add_values(1, acc, s, 0, cv, gh * cap_c * hd, k, hd, bf16);
    const float inv = 1.0f / sum;
    for (int i = 0; i < hd; i++) acc[0][i] *= inv;
    store(out, (int64_t)r * d + (int64_t)h * hd, acc[0], hd, bf16);
}

/*
 * The context aggregator's attention for one new token per row: the token's query over its own key plus the
 * k context keys its group received. ck, cv (G, H, cap_c, hd) position-major, cbias (G, cap_c) fp32; qkv
 * (rows, 3, H, hd), out (rows, H, hd). Returns 0, or -1 when a size is out of range.
 */
int API(context_attention)(int rows, int heads, int hd, int rows_per_group, int bf16, const void *qkv, void *out,
                            const void *ck, const void *cv, const float *cbias, int k, int cap_c, float scale) {
    if (hd < 16 || hd > MAX_HEAD_DIM || hd % 16 || rows_per_group < 1 || rows % rows_per_group) return -1;
    if (cap_c > MAX_KEYS || k < 0 || k > cap_c) return -1;
    for (int r = 0; r < rows; r++)
        for (int h = 0; h < heads; h++) {
            if (bf16)
                context_row(r, h, heads, hd, rows_per_group, 1, qkv, out, ck, cv, cbias, k, cap_c, scale);
            else
                context_row(r, h, heads, hd, rows_per_group, 0, qkv, out, ck, cv, cbias, k, cap_c, scale);
        }
    return 0;
}

/*
 * The beam search's reorder: for every layer l, kept row j and head h, positions 0 .. n - 1 of row index[j] of
 * src go to positions dst_pos .. dst_pos + n - 1 of row j of dst. Buffers are (layers, rows, heads, cap, hd) of
 * elem_size-byte elements (src with src_rows rows and src_cap positions, dst with dst_rows and dst_cap); src is
 * position-major or tiled (src_tiled, see tile_at), dst is tiled when dst_tiled. Only filled positions move.
 * Returns 0, or -1 on a bad size or index (nothing is written then).
 */
int API(gather)(void *dst, const void *src, const int64_t *index, int n_index, int layers, int heads, int hd,
                 int elem_size, int src_rows, int src_cap, int dst_rows, int dst_cap, int dst_pos, int n,
                 int src_tiled, int dst_tiled) {
    if (n < 0 || dst_pos < 0 || dst_pos + n > dst_cap || n > src_cap || n_index > dst_rows || hd < 1) return -1;
    if ((elem_size != 2 && elem_size != 4) || (src_tiled && src_cap % BLOCK) || (dst_tiled && dst_cap % BLOCK))
        return -1;
    for (int j = 0; j < n_index; j++)
        if (index[j] < 0 || index[j] >= src_rows) return -1;
    const int same = src_tiled == dst_tiled && (!dst_tiled || dst_pos == 0);
    const int span = same && dst_tiled ? (n + BLOCK - 1) / BLOCK * BLOCK : n; /* whole tiles when aligned */
    for (int l = 0; l < layers; l++)
        for (int j = 0; j < n_index; j++)
            for (int h = 0; h < heads; h++) {
                const int64_t from = (((int64_t)l * src_rows + index[j]) * heads + h) * src_cap * hd;
                const int64_t to = (((int64_t)l * dst_rows + j) * heads + h) * dst_cap * hd;
                const char *s = (const char *)src + from * elem_size;
                char *d = (char *)dst + to * elem_size;
                if (same) {
                    memcpy(d + (int64_t)dst_pos * hd * elem_size, s, (size_t)span * hd * elem_size);
                    continue;
                }
                for (int t = 0; t < n; t++)
                    for (int i = 0; i < hd; i++) {
                        const int64_t at_s = src_tiled ? tile_at(t, i, hd) : (int64_t)t * hd + i;
                        const int64_t at_d = dst_tiled ? tile_at(dst_pos + t, i, hd) : (int64_t)(dst_pos + t) * hd + i;
                        memcpy(d + at_d * elem_size, s + at_s * elem_size, (size_t)elem_size);
                    }
            }
    return 0;
}

/* The norm with the row held in registers: d a multiple of 16, at most 256. */
INLINE void norm_rows_registers(int rows, const int d, const int bf16, void *x, const void *y, const void *weight,
                                const void *bias, void *out, float eps) {
    enum { MAXV = 16 };
    const int nv = d / 16;
    v16 w[MAXV], b[MAXV];
    for (int c = 0; c < nv; c++) {
        w[c] = ld16(weight, 16 * c, bf16);
        b[c] = ld16(bias, 16 * c, bf16);
    }
    for (int r = 0; r < rows; r++) {
        const int64_t at = (int64_t)r * d;
        v16 v[MAXV];
        for (int c = 0; c < nv; c++) v[c] = ld16(x, at + 16 * c, bf16);
        if (y) {
            for (int c = 0; c < nv; c++) {
                v[c] += ld16(y, at + 16 * c, bf16);
                if (bf16) v[c] = round_bf16(v[c]); /* the rounded sum, as torch keeps it */
                st16(x, at + 16 * c, v[c], bf16);
            }
        }
        v16 sum = v[0];
        for (int c = 1; c < nv; c++) sum += v[c];
        const v16 mean = splat16(hsum16(sum) / (float)d);
        v16 sq = (v[0] - mean) * (v[0] - mean);
        for (int c = 1; c < nv; c++) sq += (v[c] - mean) * (v[c] - mean);
        const v16 inv = splat16(1.0f / sqrtf(hsum16(sq) / (float)d + eps));
        for (int c = 0; c < nv; c++) st16(out, at + 16 * c, (v[c] - mean) * inv * w[c] + b[c], bf16);
    }
}

/*
 * The residual add fused with the layer norm that follows it, per row of `rows` rows of width d:
 *   x += y (when y is not NULL; in the model's dtype, as torch's add would round it), then
 *   out = (x - mean) / sqrt(var + eps) * weight + bias   (statistics in fp32, the biased variance).
 * x, y, weight, bias and out hold the model's dtype (bf16 = 1: bf16, else fp32); out may not alias x.
 * Returns 0, or -1 on a bad size.
 */
/* dst[0..n) = src[at .. at + n) as fp32, sixteen at a time. */
INLINE void load_row(float *dst, const void *src, int64_t at, int64_t n, const int bf16) {
    int64_t i = 0;
    for (; i + 16 <= n; i += 16) stf16(dst + i, ld16(src, at + i, bf16));
    for (; i < n; i++) dst[i] = ld1(src, at + i, bf16);
}

INLINE void add_layer_norm_rows(int rows, int d, const int bf16, void *x, const void *y, const void *weight,
                                const void *bias, void *out, float eps) {
    float row[4 * MAX_KEYS], other[4 * MAX_KEYS], w[4 * MAX_KEYS], b[4 * MAX_KEYS];
    load_row(w, weight, 0, d, bf16);
    load_row(b, bias, 0, d, bf16);
    for (int r = 0; r < rows; r++) {
        const int64_t at = (int64_t)r * d;
        load_row(row, x, at, d, bf16);
        if (y) {
            load_row(other, y, at, d, bf16);
#pragma omp simd
            for (int i = 0; i < d; i++) row[i] += other[i];
            store(x, at, row, d, bf16);
            if (bf16) load_row(row, x, at, d, 1); /* the rounded sum, as torch keeps it */
        }
        float mean = 0.0f;
#pragma omp simd reduction(+ : mean)
        for (int i = 0; i < d; i++) mean += row[i];
        mean /= (float)d;
        float var = 0.0f;
#pragma omp simd reduction(+ : var)
        for (int i = 0; i < d; i++) var += (row[i] - mean) * (row[i] - mean);
        const float inv = 1.0f / sqrtf(var / (float)d + eps);
#pragma omp simd
        for (int i = 0; i < d; i++) row[i] = (row[i] - mean) * inv * w[i] + b[i];
        store(out, at, row, d, bf16);
    }
}

/*
 * The residual add fused with the layer norm that follows it, per row of `rows` rows of width d:
 *   x += y (when y is not NULL; in the model's dtype, as torch's add would round it), then
 *   out = (x - mean) / sqrt(var + eps) * weight + bias   (statistics in fp32, the biased variance).
 * x, y, weight, bias and out hold the model's dtype (bf16 = 1: bf16, else fp32); out may not alias x.
 * Returns 0, or -1 on a bad size.
 */
int API(add_layer_norm)(int rows, int d, int bf16, void *x, const void *y, const void *weight, const void *bias,
                         void *out, float eps) {
    if (rows < 0 || d < 1 || d > 4 * MAX_KEYS) return -1;
#define NORM(D)                                                                         \
    case D:                                                                             \
        if (bf16)                                                                       \
            norm_rows_registers(rows, D, 1, x, y, weight, bias, out, eps);              \
        else                                                                            \
            norm_rows_registers(rows, D, 0, x, y, weight, bias, out, eps);              \
        return 0;
    switch (d) { /* the usual widths with the row in registers */
        NORM(64)
        NORM(128)
        NORM(256)
        default:
            break;
    }
#undef NORM
    if (bf16)
        add_layer_norm_rows(rows, d, 1, x, y, weight, bias, out, eps);
    else
        add_layer_norm_rows(rows, d, 0, x, y, weight, bias, out, eps);
    return 0;
}

/* ------------------------------------------------------------------------------------------------------------
 * The whole incremental step of one token per row: embedding, every transformer block, the final norm and the
 * decoder (context aggregator, MLP, output head), in one call. The matrix products go to the BLAS that torch
 * ships (MKL's sgemm_ for fp32, cblas_gemm_bf16bf16f32 for bf16, both found by the caller at run time), the
 * rest (norms, the exact GELU, attention) is the code above. Every intermediate is rounded to the model's dtype where torch's ops would round it.
 * ------------------------------------------------------------------------------------------------------------ */

#define MAX_LAYERS 64

typedef void (*sgemm_fn)(const char *transa, const char *transb, const int *m, const int *n, const int *k,
                         const float *alpha, const float *a, const int *lda, const float *b, const int *ldb,
                         const float *beta, float *c, const int *ldc);
typedef void (*gemm_bf16_fn)(int layout, int transa, int transb, int m, int n, int k, float alpha, const void *a,
                             int lda, const void *b, int ldb, float beta, float *c, int ldc);

typedef struct {
    int n_layer, d, heads, vocab, transition_dim, bf16, t0, cap_p, cap_b, cap_e, ctx_k;
    int acc_width; /* floats per row of acc */
    float eps, scale;
    sgemm_fn sgemm;
    gemm_bf16_fn gemm_bf16;
    const int64_t *row_base; /* per row: (agent * transition_dim) * vocab, the embedding rows of its agent */
    const void *tok_emb, *pos_emb;
    const void *ln1_w[MAX_LAYERS], *ln1_b[MAX_LAYERS], *qkv_w[MAX_LAYERS], *qkv_b[MAX_LAYERS];
    const void *proj_w[MAX_LAYERS], *proj_b[MAX_LAYERS], *ln2_w[MAX_LAYERS], *ln2_b[MAX_LAYERS];
    const void *fc_w[MAX_LAYERS], *fc_b[MAX_LAYERS], *fc2_w[MAX_LAYERS], *fc2_b[MAX_LAYERS];
    const void *lnf_w, *lnf_b;
    const void *agg_ln_w, *agg_ln_b, *agg_qkv_w, *agg_qkv_b, *agg_proj_w, *agg_proj_b; /* agg_qkv_w NULL: none */
    const void *ck, *cv;
    const float *cbias;
    const void *dec_ln_w, *dec_ln_b, *dec_fc_w, *dec_fc_b;
    const void *head_w;      /* (transition_dim, d, vocab) */
    const void *head_b;      /* (transition_dim, vocab), -inf where a head cannot predict the value */
    const void *pk[MAX_LAYERS], *pv[MAX_LAYERS];
    const float *pbias, *pos_bias;   /* pos_bias: by window position */
    void *bk[MAX_LAYERS], *bv[MAX_LAYERS], *ek[MAX_LAYERS], *ev[MAX_LAYERS];
    void *x, *h, *y, *qkv, *hidden;  /* (rows, d) x3 of the model's dtype, (rows, 3d), (rows, 4d) */
    float *acc;                      /* (rows, max(4d, vocab)) fp32 */
    void *logits;                    /* (rows, vocab) of the model's dtype */
} Model;

/* The interface the Python binding mirrors (comat_core/planning/kernels/__init__.py): bump COMAT_ABI with any
 * change to an entry point's arguments or to Model; the binding refuses a library whose answers differ. */
#define COMAT_ABI 2
int API(abi_version)(void) { return COMAT_ABI; }
int API(model_size)(void) { return (int)sizeof(Model); }

/* y (rows, out) = x (rows, in) . w^T + b, w (out, in); x, w, b, y of the model's dtype; acc fp32 scratch. */
static void linear(const Model *m, int rows, int in, int out, const void *x, const void *w, const void *b, void *y,
                   float *acc) {
    if (m->bf16) {
        m->gemm_bf16(101 /* row-major */, 111 /* no transpose */, 112 /* transpose */, rows, out, in, 1.0f, x, in, w,
                     in, 0.0f, acc, out);
        float bias[4 * MAX_KEYS];
        for (int o = 0; o < out; o++) bias[o] = ld1(b, o, 1);
        for (int r = 0; r < rows; r++) {
            float *row = acc + (int64_t)r * out;
            for (int o = 0; o < out; o++) row[o] += bias[o];
            store(y, (int64_t)r * out, row, out, 1);
        }
    } else { /* exactly torch's addmm: the bias broadcast into the output, then C = W^T-major product + C */
        float *dst = (float *)y;
        for (int r = 0; r < rows; r++) memcpy(dst + (int64_t)r * out, b, (size_t)out * sizeof(float));
        const float one = 1.0f;
        m->sgemm("T", "N", &out, &rows, &in, &one, (const float *)w, &in, (const float *)x, &in, &one, dst, &out);
    }
}

/* x = gelu(x) in place (the exact, erf form), n elements, in one pass. */
static void gelu(const Model *m, void *x, int64_t n) {
    int64_t i = 0;
    if (m->bf16)
        for (; i + 16 <= n; i += 16) st16(x, i, gelu16(ld16(x, i, 1)), 1);
    else
        for (; i + 16 <= n; i += 16) st16(x, i, gelu16(ld16(x, i, 0)), 0);
    for (; i < n; i++) { /* a tail of fewer than 16 */
        float lanes[16] = {0};
        lanes[0] = ld1(x, i, m->bf16);
        const v16 g = gelu16(ldf16(lanes));
        lanes[0] = g[0];
        store(x, i, lanes, 1, m->bf16);
    }
}

static void norm(const Model *m, int rows, void *x, const void *y, const void *w, const void *b, void *out) {
    API(add_layer_norm)(rows, m->d, m->bf16, x, y, w, b, out, m->eps); /* d <= 1024: checked by the caller */
}

/*
 * One token per row: rows tokens (int64) at window position pos -> logits (rows, vocab) in m->logits. The
 * caches get the new keys/values as comat_step_attention describes (nb, ne already counting the new token).
 * Returns 0, or -1 when a size is out of range.
 */
int API(token_step)(const Model *m, int rows, int rows_per_group, int expand, int write_exp, int nb, int ne,
                     int pos, const int64_t *tokens) {
    const int d = m->d, hd = d / m->heads, c = m->transition_dim, col = pos % c;
    if (m->n_layer < 1 || m->n_layer > MAX_LAYERS || d % m->heads || rows < 1 || d > MAX_KEYS) return -1;
    const int es = m->bf16 ? 2 : 4;
    if (m->cap_p % BLOCK || m->cap_b % BLOCK || m->acc_width < 4 * d || m->acc_width < m->vocab) return -1;
    for (int r = 0; r < rows; r++) { /* embedding: the token (a placeholder for reward-to-go) plus the position */
        const int64_t token = col == c - 1 ? 0 : tokens[r];
        if (token < 0 || token >= m->vocab) return -1;
        const int64_t id = m->row_base[r] + (int64_t)col * m->vocab + token;
        float row[MAX_KEYS];
        for (int i = 0; i < d; i++) row[i] = ld1(m->tok_emb, id * d + i, m->bf16) + ld1(m->pos_emb, (int64_t)pos * d + i, m->bf16);
        store(m->x, (int64_t)r * d, row, d, m->bf16);
    }
    const float *b_bias = m->pos_bias + m->t0, *e_bias = m->pos_bias + m->t0 + nb;
    /* Buffers: x the residual stream, h the normed stream (and attention outputs), y linear outputs. */
    for (int l = 0; l < m->n_layer; l++) {
        norm(m, rows, m->x, l ? m->y : NULL, m->ln1_w[l], m->ln1_b[l], m->h); /* y: the previous block's MLP */
        linear(m, rows, d, 3 * d, m->h, m->qkv_w[l], m->qkv_b[l], m->qkv, m->acc);
        if (API(step_attention)(rows, m->heads, hd, rows_per_group, expand, m->bf16, m->qkv, m->h, m->pk[l],
                                 m->pv[l], m->pbias, m->t0, m->cap_p, m->bk[l], m->bv[l], b_bias, nb, m->cap_b,
                                 m->ek[l], m->ev[l], e_bias, ne, m->cap_e, write_exp, m->scale))
            return -1;
        linear(m, rows, d, d, m->h, m->proj_w[l], m->proj_b[l], m->y, m->acc);
        norm(m, rows, m->x, m->y, m->ln2_w[l], m->ln2_b[l], m->h);
        linear(m, rows, d, 4 * d, m->h, m->fc_w[l], m->fc_b[l], m->hidden, m->acc);
        gelu(m, m->hidden, (int64_t)rows * 4 * d);
        linear(m, rows, 4 * d, d, m->hidden, m->fc2_w[l], m->fc2_b[l], m->y, m->acc);
    }
    norm(m, rows, m->x, m->y, m->lnf_w, m->lnf_b, m->h); /* h: the trajectory embedding */
    if (m->agg_qkv_w) { /* the context aggregator: attention over itself and the received context */
        norm(m, rows, m->h, NULL, m->agg_ln_w, m->agg_ln_b, m->y);
        linear(m, rows, d, 3 * d, m->y, m->agg_qkv_w, m->agg_qkv_b, m->qkv, m->acc);
        if (API(context_attention)(rows, m->heads, hd, rows_per_group, m->bf16, m->qkv, m->y, m->ck, m->cv,
                                    m->cbias, m->ctx_k, m->ctx_k, m->scale))
            return -1;
        linear(m, rows, d, d, m->y, m->agg_proj_w, m->agg_proj_b, m->x, m->acc);
        norm(m, rows, m->h, m->x, m->dec_ln_w, m->dec_ln_b, m->y);
    } else {
        norm(m, rows, m->h, NULL, m->dec_ln_w, m->dec_ln_b, m->y);
    }
    linear(m, rows, d, d, m->y, m->dec_fc_w, m->dec_fc_b, m->hidden, m->acc);
    gelu(m, m->hidden, (int64_t)rows * d);
    /* the head of this column: logits = y . head_w[col] + head_b[col] (a product, then the bias, as torch) */
    const int v = m->vocab;
    const char *w = (const char *)m->head_w + (int64_t)col * d * v * es;
    if (m->bf16) {
        m->gemm_bf16(101, 111, 111, rows, v, d, 1.0f, m->hidden, d, w, v, 0.0f, m->acc, v);
        uint16_t *out = (uint16_t *)m->logits;
        for (int r = 0; r < rows; r++)
            for (int i = 0; i < v; i++) {
                const float p = ld1(&(uint16_t){bf16_round(m->acc[(int64_t)r * v + i])}, 0, 1);
                out[(int64_t)r * v + i] = bf16_round(p + ld1(m->head_b, (int64_t)col * v + i, 1));
            }
    } else {
        const float one = 1.0f, zero = 0.0f;
        float *out = (float *)m->logits;
        m->sgemm("N", "N", &v, &rows, &d, &one, (const float *)w, &v, (const float *)m->hidden, &d, &zero, out, &v);
        const float *b = (const float *)m->head_b + (int64_t)col * v;
        for (int r = 0; r < rows; r++)
            for (int i = 0; i < v; i++) out[(int64_t)r * v + i] += b[i];
    }
    return 0;
}

/* Row r's top-1 token over its logits (the first maximum, as torch.argmax; a NaN wins, the first one). */
INLINE int64_t top1(const void *logits, int64_t at, int v, int bf16) {
    float best = ld1(logits, at, bf16);
    int64_t arg = 0;
    if (best != best) return 0;
    for (int i = 1; i < v; i++) {
        const float x = ld1(logits, at + i, bf16);
        if (x > best) best = x, arg = i;
        else if (x != x) return i;
    }
    return arg;
}

/*
 * n tokens per row taken top-1, one after the other, with no sampling in between (the observation tokens of a
 * search step): tokens (n, rows) int64 holds each row's first token in its first row on entry and the tokens
 * chosen after it in the others on return; the logits after the last token are in m->logits. Rows are beams
 * (not expanding), nb the beam part's length before the first token, pos the first token's window position.
 *
 * The rows go through all n tokens chunk_rows rows at a time (whole groups, or a divisor of a group), so a
 * chunk's caches stay in the core's cache from one token to the next instead of being streamed from memory
 * once per token for every row. The scratch buffers are shared by the chunks. A row's arithmetic does not
 * depend on the chunk it is in, as long as a chunk has at least as many rows as a matrix product needs for
 * that (the caller's choice of chunk_rows). Returns 0, or -1 when a size or token is out of range.
 */
int API(token_run)(const Model *m, int rows, int rows_per_group, int nb, int pos, int n, int64_t *tokens,
                    int chunk_rows) {
    if (rows < 1 || rows_per_group < 1 || rows % rows_per_group || n < 1 || chunk_rows < 1 || nb < 0) return -1;
    if (chunk_rows % rows_per_group && rows_per_group % chunk_rows) return -1;
    if (nb + n > m->cap_b) return -1;
    const int es = m->bf16 ? 2 : 4, hd = m->d / m->heads;
    /* rows per group within a chunk: a chunk of part of a group is a group of its own */
    const int per_group = chunk_rows < rows_per_group ? chunk_rows : rows_per_group;
    for (int r0 = 0; r0 < rows; r0 += chunk_rows) {
        const int cr = rows - r0 < chunk_rows ? rows - r0 : chunk_rows, g0 = r0 / rows_per_group;
        Model c = *m; /* the chunk's view: its rows, beams, groups; the scratch from the start */
        c.row_base = m->row_base + r0;
        c.logits = (char *)m->logits + (int64_t)r0 * m->vocab * es;
        c.pbias = m->pbias + (int64_t)g0 * m->cap_p;
        const int64_t p_off = (int64_t)g0 * m->heads * m->cap_p * hd * es;
        const int64_t b_off = (int64_t)r0 * m->heads * m->cap_b * hd * es;
        for (int l = 0; l < m->n_layer; l++) {
            c.pk[l] = (const char *)m->pk[l] + p_off, c.pv[l] = (const char *)m->pv[l] + p_off;
            c.bk[l] = (char *)m->bk[l] + b_off, c.bv[l] = (char *)m->bv[l] + b_off;
        }
        if (m->agg_qkv_w) {
            const int64_t c_off = (int64_t)g0 * m->heads * m->ctx_k * hd * es;
            c.ck = (const char *)m->ck + c_off, c.cv = (const char *)m->cv + c_off;
            c.cbias = m->cbias + (int64_t)g0 * m->ctx_k;
        }
        for (int k = 0; k < n; k++) {
            int64_t *now = tokens + (int64_t)k * rows + r0;
            if (API(token_step)(&c, cr, per_group, 1, 0, nb + k + 1, 0, pos + k, now)) return -1;
            if (k + 1 < n)
                for (int r = 0; r < cr; r++) now[rows + r] = top1(c.logits, (int64_t)r * m->vocab, m->vocab, m->bf16);
        }
    }
    return 0;
}
