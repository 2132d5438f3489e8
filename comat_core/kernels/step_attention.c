/*
 * Incremental attention of COMAT's beam search: one layer, one new token per row.
 *
 * The planner's rows are grouped: group g (one agent of one request) holds rows g*R .. g*R + R - 1, and while a
 * step's action and reward tokens are generated every beam is expanded into E consecutive rows. A row attends,
 * in one softmax, to keys from three places:
 *   - the prefix of its group (history + current observation), encoded once and shared by the group's rows;
 *   - the completed search steps of its beam (row / E), shared by the beam's expansions;
 *   - while expanding, its own tokens of the current step.
 * The new token's key and value are written first (a token attends to itself). Keys with bias -inf are masked.
 *
 * Layouts (fp32). The prefix keys, read by many rows, are stored transposed (hd before positions) so that a
 * block of BLOCK positions is scored for QUERIES rows at once, one vector per key dimension; their capacity is
 * a multiple of BLOCK and unused positions hold finite values. The per-beam and per-row parts, read by one or
 * E rows and written every token, are position-major, so a new token is one contiguous write.
 *   prefix:    pk (G, H, hd, cap_p), pv (G, H, cap_p, hd), pbias (G, cap_p), t0 <= cap_p positions
 *   beams:     bk, bv (rows / E, H, cap_b, hd), bbias (cap_b), nb positions
 *   expansion: ek, ev (rows, H, cap_e, hd), ebias (cap_e), ne positions
 *   qkv (rows, 3, H, hd) and out (rows, H, hd): fp32 or bf16 (bf16 rounded to nearest even).
 *
 * Rows are computed in blocks of QUERIES rows of one group (the prefix is a small matrix product there), each
 * row's arithmetic in the same order whatever the block or batch: a row's result depends on its own inputs
 * only, so a plan does not depend on what shares its batch. No allocation, no global state, no threads: the
 * caller may run calls on disjoint buffers in parallel (ctypes releases the GIL).
 */

#include <math.h>
#include <stdint.h>
#include <string.h>

#define BLOCK 16       /* positions per score block */
#define QUERIES 4      /* rows per prefix product */
#define MAX_KEYS 1024  /* per part */
#define MAX_HEAD_DIM 128

static inline float bf16_load(const uint16_t *p) {
    uint32_t bits = (uint32_t)(*p) << 16;
    float f;
    memcpy(&f, &bits, sizeof f);
    return f;
}

static inline uint16_t bf16_round(float f) {
    uint32_t bits;
    memcpy(&bits, &f, sizeof bits);
    if ((bits & 0x7fffffffu) > 0x7f800000u) return (uint16_t)((bits >> 16) | 0x40u); /* NaN stays NaN */
    bits += 0x7fffu + ((bits >> 16) & 1u);
    return (uint16_t)(bits >> 16);
}

static inline void load_vec(float *dst, const void *src, int64_t offset, int n, int bf16, float scale) {
    if (bf16) {
        const uint16_t *s = (const uint16_t *)src + offset;
        for (int i = 0; i < n; i++) dst[i] = bf16_load(s + i) * scale;
    } else {
        const float *s = (const float *)src + offset;
        for (int i = 0; i < n; i++) dst[i] = s[i] * scale;
    }
}

static inline void store_vec(void *dst, int64_t offset, const float *src, int n, int bf16) {
    if (bf16) {
        uint16_t *d = (uint16_t *)dst + offset;
        for (int i = 0; i < n; i++) d[i] = bf16_round(src[i]);
    } else {
        memcpy((float *)dst + offset, src, (size_t)n * sizeof(float));
    }
}

/* exp(x) for x <= 0 (Cephes' single-precision polynomial, about 1 ulp); vectorizable, unlike libm's expf. */
static inline float exp_nonpositive(float x) {
    x = x < -87.0f ? -87.0f : x;
    /* round to nearest by the 1.5 * 2^23 trick (floorf would not vectorize without -ffast-math) */
    const float z = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
    float r = x - z * 0.693359375f;
    r = r + z * 2.12194440e-4f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    uint32_t bits = (uint32_t)((int32_t)z + 127) << 23;
    float s;
    memcpy(&s, &bits, sizeof s);
    return p * s;
}

/* Eight floats: GCC/Clang vector extensions, one AVX register (or two SSE/NEON registers elsewhere). */
typedef float v8 __attribute__((vector_size(32)));

static inline v8 ld8(const float *p) {
    v8 v;
    memcpy(&v, p, sizeof v);
    return v;
}

static inline void st8(float *p, v8 v) { memcpy(p, &v, sizeof v); }

static inline float hsum8(v8 v) {
    return ((v[0] + v[4]) + (v[1] + v[5])) + ((v[2] + v[6]) + (v[3] + v[7]));
}

/* s[j][0..n) = q[j] . keys + bias for QUERIES query rows over transposed keys kt (hd, cap), whole blocks. */
static inline __attribute__((always_inline)) void scores_rows(float s[QUERIES][MAX_KEYS],
                                                              float q[QUERIES][MAX_HEAD_DIM], const float *kt,
                                                              const float *bias, int n, int cap, int hd) {
    for (int t = 0; t < n; t += BLOCK) {
        v8 a[QUERIES][2];
        for (int j = 0; j < QUERIES; j++) {
            a[j][0] = ld8(bias + t);
            a[j][1] = ld8(bias + t + 8);
        }
        for (int i = 0; i < hd; i++) {
            const float *row = kt + (int64_t)i * cap + t;
            const v8 k0 = ld8(row), k1 = ld8(row + 8);
            for (int j = 0; j < QUERIES; j++) {
                a[j][0] += q[j][i] * k0;
                a[j][1] += q[j][i] * k1;
            }
        }
        for (int j = 0; j < QUERIES; j++) {
            st8(&s[j][t], a[j][0]);
            st8(&s[j][t + 8], a[j][1]);
        }
    }
}

/* s[0..n) = q . keys + bias for one query row over transposed keys kt (hd, cap), whole blocks (the context). */
static inline __attribute__((always_inline)) void scores_row(float *s, const float *q, const float *kt, const float *bias, int n, int cap, int hd) {
    for (int t = 0; t < n; t += BLOCK) {
        float a[BLOCK];
        for (int j = 0; j < BLOCK; j++) a[j] = bias[t + j];
        for (int i = 0; i < hd; i++) {
            const float *row = kt + (int64_t)i * cap + t;
            const float x = q[i];
#pragma omp simd
            for (int j = 0; j < BLOCK; j++) a[j] += x * row[j];
        }
        memcpy(s + t, a, sizeof a);
    }
}

/* s[0..n) = q . keys[t] + bias for one query row over keys (n, hd) stored position-major (hd % 8 == 0). */
static inline __attribute__((always_inline)) void scores_dot(float *s, const float *q, const float *keys,
                                                             const float *bias, int n, int hd) {
    for (int t = 0; t < n; t++) {
        const float *k = keys + (int64_t)t * hd;
        v8 a = ld8(q) * ld8(k);
        for (int c = 8; c < hd; c += 8) a += ld8(q + c) * ld8(k + c);
        s[t] = hsum8(a) + bias[t];
    }
}

static inline float max_of(const float *s, int n, float m) {
#pragma omp simd reduction(max : m)
    for (int t = 0; t < n; t++) m = s[t] > m ? s[t] : m;
    return m;
}

/* Scores -> unnormalized weights exp(s - m) in place (masked: exactly 0); returns their sum. */
static inline float exp_weights(float *s, int n, float m) {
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

/* acc += sum_t w[t] * values[t] over n positions of values (n, hd), hd % 8 == 0, in chunks of 32 floats. */
static inline __attribute__((always_inline)) void add_values(float *acc, const float *w, const float *values, int n,
                                                             int hd) {
    for (int c0 = 0; c0 < hd; c0 += 32) {
        const int nc = (hd - c0 < 32 ? hd - c0 : 32) / 8;
        v8 a[4];
        for (int c = 0; c < nc; c++) a[c] = ld8(acc + c0 + 8 * c);
        for (int t = 0; t < n; t++) {
            const float *v = values + (int64_t)t * hd + c0;
            for (int c = 0; c < nc; c++) a[c] += w[t] * ld8(v + 8 * c);
        }
        for (int c = 0; c < nc; c++) st8(acc + c0 + 8 * c, a[c]);
    }
}

/* The same for QUERIES rows sharing the values (the prefix): each value vector is loaded once for all rows. */
static inline __attribute__((always_inline)) void add_values_rows(float acc[QUERIES][MAX_HEAD_DIM],
                                                                  float w[QUERIES][MAX_KEYS], const float *values,
                                                                  int n, int hd) {
    for (int c0 = 0; c0 < hd; c0 += 32) {
        const int nc = (hd - c0 < 32 ? hd - c0 : 32) / 8;
        v8 a[QUERIES][4];
        for (int j = 0; j < QUERIES; j++)
            for (int c = 0; c < nc; c++) a[j][c] = ld8(acc[j] + c0 + 8 * c);
        for (int t = 0; t < n; t++) {
            const float *v = values + (int64_t)t * hd + c0;
            for (int c = 0; c < nc; c++) {
                const v8 y = ld8(v + 8 * c);
                for (int j = 0; j < QUERIES; j++) a[j][c] += w[j][t] * y;
            }
        }
        for (int j = 0; j < QUERIES; j++)
            for (int c = 0; c < nc; c++) st8(acc[j] + c0 + 8 * c, a[j][c]);
    }
}

static int padded(int n) { return (n + BLOCK - 1) / BLOCK * BLOCK; }

/* One block of up to QUERIES rows of group g (rows row[0..n_q), padded by repeating the last), one head. */
static inline __attribute__((always_inline)) void attend_block(
    const int hd, int heads, int h, int g, const int row[QUERIES], int n_q, int expand, int qkv_bf16, int out_bf16,
    const void *qkv, void *out, const float *pk, const float *pv, const float *pbias, int t0, int cap_p,
    const float *bk, const float *bv, const float *bbias, int nb, int cap_b, const float *ek, const float *ev,
    const float *ebias, int ne, int cap_e, float scale) {
    static _Thread_local float q[QUERIES][MAX_HEAD_DIM], acc[QUERIES][MAX_HEAD_DIM];
    static _Thread_local float sp[QUERIES][MAX_KEYS], sb[QUERIES][MAX_KEYS], se[QUERIES][MAX_KEYS];
    const int d = heads * hd;
    const int64_t gh = (int64_t)g * heads + h;
    for (int j = 0; j < QUERIES; j++) load_vec(q[j], qkv, (int64_t)row[j] * 3 * d + (int64_t)h * hd, hd, qkv_bf16, scale);
    scores_rows(sp, q, pk + gh * hd * cap_p, pbias + (int64_t)g * cap_p, padded(t0), cap_p, hd);
    float sum[QUERIES];
    for (int j = 0; j < QUERIES; j++) {
        const int64_t bh = (int64_t)(row[j] / expand) * heads + h, rh = (int64_t)row[j] * heads + h;
        float m = max_of(sp[j], t0, -INFINITY);
        if (j < n_q) {
            scores_dot(sb[j], q[j], bk + bh * cap_b * hd, bbias, nb, hd);
            m = max_of(sb[j], nb, m);
            if (ne) {
                scores_dot(se[j], q[j], ek + rh * cap_e * hd, ebias, ne, hd);
                m = max_of(se[j], ne, m);
            }
            sum[j] = exp_weights(sp[j], t0, m) + exp_weights(sb[j], nb, m) + (ne ? exp_weights(se[j], ne, m) : 0);
        } else {
            sum[j] = exp_weights(sp[j], t0, m); /* a repeated row: its prefix product is shared, never stored */
        }
        for (int i = 0; i < hd; i++) acc[j][i] = 0.0f;
    }
    add_values_rows(acc, sp, pv + gh * cap_p * hd, t0, hd);
    for (int j = 0; j < n_q; j++) {
        const int64_t bh = (int64_t)(row[j] / expand) * heads + h, rh = (int64_t)row[j] * heads + h;
        add_values(acc[j], sb[j], bv + bh * cap_b * hd, nb, hd);
        if (ne) add_values(acc[j], se[j], ev + rh * cap_e * hd, ne, hd);
        const float inv = 1.0f / sum[j];
        for (int i = 0; i < hd; i++) acc[j][i] *= inv;
        store_vec(out, (int64_t)row[j] * d + (int64_t)h * hd, acc[j], hd, out_bf16);
    }
}

/* Write the new token of row r: its key (transposed) and value at the end of the beam or expansion part. */
static inline void write_token(int r, int heads, int hd, int expand, int qkv_bf16, const void *qkv, float *bk,
                               float *bv, int nb, int cap_b, float *ek, float *ev, int ne, int cap_e, int write_exp) {
    const int d = heads * hd;
    for (int h = 0; h < heads; h++) {
        const int64_t k_at = (int64_t)r * 3 * d + d + (int64_t)h * hd, v_at = k_at + d;
        if (write_exp) {
            const int64_t head = (int64_t)r * heads + h;
            load_vec(ek + (head * cap_e + (ne - 1)) * hd, qkv, k_at, hd, qkv_bf16, 1.0f);
            load_vec(ev + (head * cap_e + (ne - 1)) * hd, qkv, v_at, hd, qkv_bf16, 1.0f);
        } else {
            const int64_t head = (int64_t)(r / expand) * heads + h;
            load_vec(bk + (head * cap_b + (nb - 1)) * hd, qkv, k_at, hd, qkv_bf16, 1.0f);
            load_vec(bv + (head * cap_b + (nb - 1)) * hd, qkv, v_at, hd, qkv_bf16, 1.0f);
        }
    }
}

static inline __attribute__((always_inline)) void step_rows(
    const int hd, int rows, int heads, int rows_per_group, int expand, int qkv_bf16, int out_bf16, const void *qkv,
    void *out, const float *pk, const float *pv, const float *pbias, int t0, int cap_p, float *bk, float *bv,
    const float *bbias, int nb, int cap_b, float *ek, float *ev, const float *ebias, int ne, int cap_e, int write_exp,
    float scale) {
    for (int g = 0; g < rows / rows_per_group; g++) {
        const int group_end = (g + 1) * rows_per_group;
        for (int r0 = g * rows_per_group; r0 < group_end; r0 += QUERIES) {
            const int n_q = group_end - r0 < QUERIES ? group_end - r0 : QUERIES;
            int row[QUERIES];
            for (int j = 0; j < QUERIES; j++) row[j] = r0 + (j < n_q ? j : n_q - 1);
            for (int j = 0; j < n_q; j++) /* each row writes only its own slots: no other row reads them here */
                write_token(row[j], heads, hd, expand, qkv_bf16, qkv, bk, bv, nb, cap_b, ek, ev, ne, cap_e, write_exp);
            for (int h = 0; h < heads; h++)
                attend_block(hd, heads, h, g, row, n_q, expand, qkv_bf16, out_bf16, qkv, out, pk, pv, pbias, t0,
                             cap_p, bk, bv, bbias, nb, cap_b, ek, ev, ebias, ne, cap_e, scale);
        }
    }
}

/*
 * One layer's attention for `rows` new tokens (see the layouts above). The new token goes to position nb - 1
 * of the beam part (write_exp = 0; then expand must be 1 and ne 0) or to position ne - 1 of the expansion part
 * (write_exp = 1). Returns 0, or -1 when a size is out of range (nothing is written then).
 */
int comat_step_attention(int rows, int heads, int hd, int rows_per_group, int expand, int qkv_bf16, int out_bf16,
                         const void *qkv, void *out, const float *pk, const float *pv, const float *pbias, int t0,
                         int cap_p, float *bk, float *bv, const float *bbias, int nb, int cap_b, float *ek, float *ev,
                         const float *ebias, int ne, int cap_e, int write_exp, float scale) {
    if (hd < 8 || hd > MAX_HEAD_DIM || hd % 8 || rows_per_group < 1 || expand < 1 || rows % rows_per_group) return -1;
    if (rows_per_group % expand || cap_p % BLOCK) return -1;
    if (cap_p > MAX_KEYS || cap_b > MAX_KEYS || cap_e > MAX_KEYS) return -1;
    if (t0 < 1 || t0 > cap_p || nb < 0 || nb > cap_b || ne < 0 || ne > cap_e) return -1;
    if (write_exp ? ne < 1 : (nb < 1 || expand != 1 || ne != 0)) return -1;
#define STEP(HD) step_rows(HD, rows, heads, rows_per_group, expand, qkv_bf16, out_bf16, qkv, out, pk, pv, pbias, t0, \
                           cap_p, bk, bv, bbias, nb, cap_b, ek, ev, ebias, ne, cap_e, write_exp, scale)
    switch (hd) { /* a constant head size lets the compiler keep the accumulators in registers */
        case 16: STEP(16); break;
        case 32: STEP(32); break;
        case 64: STEP(64); break;
        default: STEP(hd);
    }
#undef STEP
    return 0;
}

/*
 * The context aggregator's attention for one new token per row: the token's query over its own key plus the
 * k context keys its group received. ck (G, H, hd, cap_c) transposed, cv (G, H, cap_c, hd), cbias (G, cap_c);
 * qkv (rows, 3, H, hd), out (rows, H, hd) fp32 or bf16. Returns 0, or -1 when a size is out of range.
 */
int comat_context_attention(int rows, int heads, int hd, int rows_per_group, int qkv_bf16, int out_bf16,
                            const void *qkv, void *out, const float *ck, const float *cv, const float *cbias, int k,
                            int cap_c, float scale) {
    if (hd < 8 || hd > MAX_HEAD_DIM || hd % 8 || rows_per_group < 1 || rows % rows_per_group) return -1;
    if (cap_c % BLOCK || cap_c > MAX_KEYS || k < 0 || k > cap_c) return -1;
    const int d = heads * hd;
    float q[MAX_HEAD_DIM], kself[MAX_HEAD_DIM], acc[MAX_HEAD_DIM];
    float s[MAX_KEYS];
    for (int r = 0; r < rows; r++) {
        const int g = r / rows_per_group;
        const int64_t base = (int64_t)r * 3 * d;
        for (int h = 0; h < heads; h++) {
            const int64_t gh = (int64_t)g * heads + h;
            load_vec(q, qkv, base + (int64_t)h * hd, hd, qkv_bf16, scale);
            load_vec(kself, qkv, base + d + (int64_t)h * hd, hd, qkv_bf16, 1.0f);
            load_vec(acc, qkv, base + 2 * d + (int64_t)h * hd, hd, qkv_bf16, 1.0f); /* v_self, weighted below */
            float self = 0.0f;
            for (int i = 0; i < hd; i++) self += q[i] * kself[i];
            scores_row(s, q, ck + gh * hd * cap_c, cbias + (int64_t)g * cap_c, padded(k), cap_c, hd);
            const float m = max_of(s, k, self);
            const float w_self = exp_nonpositive(self - m);
            const float sum = w_self + exp_weights(s, k, m);
            for (int i = 0; i < hd; i++) acc[i] *= w_self;
            add_values(acc, s, cv + gh * cap_c * hd, k, hd);
            const float inv = 1.0f / sum;
            for (int i = 0; i < hd; i++) acc[i] *= inv;
            store_vec(out, (int64_t)r * d + (int64_t)h * hd, acc, hd, out_bf16);
        }
    }
    return 0;
}

/*
 * The beam search's reorder: for every layer l, kept row j and head h,
 *   dst[l, j, h, dst_pos : dst_pos + n] = src[l, index[j], h, 0 : n]
 * over buffers (layers, rows, heads, cap, hd) fp32 (src with src_rows rows and src_cap positions, dst with
 * dst_rows rows and dst_cap positions). Only the filled positions move. Returns 0, or -1 on a bad index.
 */
int comat_gather(float *dst, const float *src, const int64_t *index, int n_index, int layers, int heads, int hd,
                 int src_rows, int src_cap, int dst_rows, int dst_cap, int dst_pos, int n) {
    if (n < 0 || dst_pos < 0 || dst_pos + n > dst_cap || n > src_cap || n_index > dst_rows) return -1;
    for (int j = 0; j < n_index; j++)
        if (index[j] < 0 || index[j] >= src_rows) return -1;
    const size_t bytes = (size_t)n * hd * sizeof(float);
    for (int l = 0; l < layers; l++)
        for (int j = 0; j < n_index; j++)
            for (int h = 0; h < heads; h++) {
                const float *from = src + ((((int64_t)l * src_rows + index[j]) * heads + h) * src_cap) * hd;
                float *to = dst + ((((int64_t)l * dst_rows + j) * heads + h) * dst_cap + dst_pos) * hd;
                memcpy(to, from, bytes);
            }
    return 0;
}
