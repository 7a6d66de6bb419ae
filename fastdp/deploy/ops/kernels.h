/* fastdp's CPU kernels, float32, no onnxruntime types: the math (branch-free exp, log, softplus,
 * silu), the Mamba block's inner part, LayerNorm rows, small matmuls and the whole FiLM-Mamba
 * layer. Included by fastdp_ops.c (one translation unit: everything here is static). */
#ifndef FASTDP_KERNELS_H
#define FASTDP_KERNELS_H

#include <stdint.h>
#include <string.h>
#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#endif

/* ---- math: branch-free float32 exp, log, softplus, silu --------------------------------------- */

static inline float as_float(int32_t bits) {
    float f;
    memcpy(&f, &bits, sizeof f);
    return f;
}

static inline int32_t as_bits(float f) {
    int32_t bits;
    memcpy(&bits, &f, sizeof bits);
    return bits;
}

/* 2^k e^r for integer-valued k and |r| <= ln2 / 2: e^r from its Taylor series up to r^7
   (relative error < 1e-8), 2^k from the float's exponent bits (k in [-126, 127]: normal). */
static inline float scaled_exp(float k, float r) {
    float p = 1.0f / 5040.0f;
    p = p * r + 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    return p * as_float(((int32_t)k + 127) << 23);
}

/* e^x with x clamped to [-87, 88]: k = round(x / ln2), r = x - k ln2. The clamps are written so
   that NaN lands inside the range (every comparison with NaN is false): k is then always a
   finite integer and its int conversion defined; a NaN input gives NaN back. */
static inline float exp_f(float x) {
    float c = x > -87.0f ? x : -87.0f;
    c = c < 88.0f ? c : 88.0f;
    float k = __builtin_floorf(c * 1.44269504f + 0.5f);
    /* ln2 in two parts, so that r keeps its precision for large k */
    float e = scaled_exp(k, c - k * 0.693145751953125f - k * 1.428606765330187e-06f);
    return x == x ? e : x;
}

/* 2^x for x <= 0 (the decays), clamped to [-126, 127] as exp_f (NaN in, NaN out; a positive x,
   which only a corrupt A2 gives, grows to inf and is refused by the caller) */
static inline float exp2_neg_f(float x) {
    float c = x > -126.0f ? x : -126.0f;
    c = c < 127.0f ? c : 127.0f;
    float k = __builtin_floorf(c + 0.5f);
    float e = scaled_exp(k, (c - k) * 0.693147181f);
    return x == x ? e : x;
}

/* log y for normal y >= 1: y = m 2^e with m in [sqrt(1/2), sqrt(2)), and
   log m = 2 atanh(s), s = (m - 1) / (m + 1), |s| < 0.172, from the series up to s^9. */
static inline float log_f(float y) {
    int32_t bits = as_bits(y);
    float e = (float)((bits >> 23) - 127);
    float m = as_float((bits & 0x007fffff) | 0x3f800000); /* [1, 2) */
    int big = m > 1.41421356f;
    m = big ? m * 0.5f : m;
    e = big ? e + 1.0f : e;
    float s = (m - 1.0f) / (m + 1.0f), s2 = s * s;
    float series = 2.0f / 9.0f;
    series = series * s2 + 2.0f / 7.0f;
    series = series * s2 + 2.0f / 5.0f;
    series = series * s2 + 2.0f / 3.0f;
    series = series * s2 + 2.0f;
    return s * series + e * 0.693147181f;
}

/* softplus as torch: x above 20; else log1p(e^x), with the (1 + w) rounding compensated:
   log1p(w) = log(1 + w) * w / ((1 + w) - 1), and w itself when 1 + w rounds to 1. */
static inline float softplus_f(float x) {
    float w = exp_f(x < 20.0f ? x : 20.0f);
    float one_plus = 1.0f + w;
    float denom = one_plus - 1.0f;
    float log1p = denom == 0.0f ? w : log_f(one_plus) * (w / (denom == 0.0f ? 1.0f : denom));
    return x > 20.0f ? x : log1p;
}

static inline float silu_f(float x) { return x / (1.0f + exp_f(-x)); }

/* mish as the export's stock form: x n / (n + 2), n = e^x (e^x + 2), e^x of min(x, 20) (tanh of
   softplus is 1 in float32 beyond); a NaN x stays NaN */
static inline float mish_f(float x) {
    const float e = exp_f(x < 20.0f ? x : 20.0f), n = e * (e + 2.0f);
    return x * (n / (n + 2.0f));
}

/* ---- small matmuls ---------------------------------------------------------------------------- */

enum { TILE_ROWS = 4, TILE_VECTORS = 3, TILE_COLS = 8 * TILE_VECTORS };

/* 8 floats as one value (GCC / clang vector extension): one AVX2 register, two SSE or NEON */
typedef float f8 __attribute__((vector_size(32)));

static inline f8 load8(const float *p) {
    f8 v;
    memcpy(&v, p, sizeof v);
    return v;
}

/* B's vectors as register operands of the FMAs: gcc otherwise reads each one from memory once per
   row (16 loads per k instead of 7: Zen 2 does 2 per cycle, so the tile was load-bound, ~63 instead
   of ~85 GFLOP/s in the C harness); an empty asm that "changes" the register forces the load */
#if defined(__AVX__) && (defined(__x86_64__) || defined(__i386__))
#define KEEP_IN_REGISTER(v) __asm__("" : "+x"(v))
#else
#define KEEP_IN_REGISTER(v) (void)0
#endif

/* C (TILE_ROWS x 8 vectors, stride ldc) += A (TILE_ROWS x K, stride lda) B (K x 8 vectors,
   stride ldb), vectors <= TILE_VECTORS a constant where it is inlined: the accumulators stay in
   registers over all of K (written with vector types: gcc's auto-vectorizer vectorizes the rows
   instead, through memory). 4 x 3 of them: AVX2's 16 registers hold them, B's 3 vectors and a
   broadcast, and 12 independent FMAs per k cover the FMA latency (8 did not: 5 cycles on Zen 2) */
static inline __attribute__((always_inline)) void matmul_tile(int vectors, int64_t K,
                                                               const float *restrict A, int64_t lda,
                                                               const float *restrict B, int64_t ldb,
                                                               float *restrict C, int64_t ldc) {
    f8 acc[TILE_ROWS][TILE_VECTORS], b[TILE_VECTORS];
    for (int i = 0; i < TILE_ROWS; ++i)
        for (int j = 0; j < vectors; ++j) acc[i][j] = load8(C + i * ldc + 8 * j);
    for (int64_t k = 0; k < K; ++k) {
        for (int j = 0; j < vectors; ++j) {
            b[j] = load8(B + k * ldb + 8 * j);
            KEEP_IN_REGISTER(b[j]);
        }
        for (int i = 0; i < TILE_ROWS; ++i) {
            const float a = A[i * lda + k];
            for (int j = 0; j < vectors; ++j) acc[i][j] += a * b[j];
        }
    }
    for (int i = 0; i < TILE_ROWS; ++i)
        for (int j = 0; j < vectors; ++j) memcpy(C + i * ldc + 8 * j, &acc[i][j], sizeof(f8));
}

/* the same for an edge tile of rows <= TILE_ROWS, cols <= TILE_COLS */
static void matmul_edge(int64_t rows, int64_t cols, int64_t K, const float *restrict A,
                        int64_t lda, const float *restrict B, int64_t ldb, float *restrict C,
                        int64_t ldc) {
    for (int64_t i = 0; i < rows; ++i)
        for (int64_t k = 0; k < K; ++k) {
            const float a = A[i * lda + k];
            for (int64_t j = 0; j < cols; ++j) C[i * ldc + j] += a * B[k * ldb + j];
        }
}

/* C (M x N, row-major) += A (M x K, row-major) B, with B (K x N) stored as column panels:
   panels[p][k][j] = B[k][p PANEL + j], (ceil(N / PANEL), K, PANEL) zero-padded, so that each
   tile reads its part of B front to back (the export writes the weights so) */
enum { PANEL = TILE_COLS };

static void matmul_panels(int64_t M, int64_t K, int64_t N, const float *A, const float *panels,
                          float *C) {
    for (int64_t j = 0; j < N; j += PANEL) {
        const float *panel = panels + (j / PANEL) * K * PANEL;
        const int64_t cols = N - j < PANEL ? N - j : PANEL;
        for (int64_t i = 0; i < M; i += TILE_ROWS) {
            const int64_t rows = M - i < TILE_ROWS ? M - i : TILE_ROWS;
            const float *Ai = A + i * K;
            float *Cij = C + i * N + j;
            if (rows == TILE_ROWS && cols == PANEL)
                matmul_tile(3, K, Ai, K, panel, PANEL, Cij, N);
            else if (rows == TILE_ROWS && cols == 16)
                matmul_tile(2, K, Ai, K, panel, PANEL, Cij, N);
            else if (rows == TILE_ROWS && cols == 8)
                matmul_tile(1, K, Ai, K, panel, PANEL, Cij, N);
            else
                matmul_edge(rows, cols, K, Ai, K, panel, PANEL, Cij, N);
        }
    }
}

/* ---- the block ------------------------------------------------------------------------------ */

enum { BLOCK = 16 }; /* channels per register block: one AVX-512 vector */

typedef struct Shape {
    int64_t batch, length, dim, kernel, n_state, rank, proj; /* proj = rank + 2 n_state */
} Shape;

/* 2^x for the decays of inference, x = delta A2 with delta >= 0 (softplus) and A2 <= 0 (the ops
   refuse any other A2): so x is in [-inf, 0], or NaN from inf * 0. Clamped to [-126, 0] (NaN lands
   on -126: every comparison with NaN is false), rounded to the nearest integer k by adding
   1.5 2^23 (k is then the low bits of the sum: no float-to-int conversion), f = x - k in
   [-1/2, 1/2], 2^f by a degree-6 polynomial fitted on that interval (relative error < 1e-7, as
   exp2_neg_f's), 2^k from the exponent bits. About half of exp2_neg_f's instructions, which keeps
   NaN (the training scan's inputs are not checked). */
static inline float exp2_decay_f(float x) {
    float c = x > -126.0f ? x : -126.0f;
    c = c < 0.0f ? c : 0.0f;
    const float magic = 12582912.0f; /* 1.5 2^23: its ulp is 1 */
    const float shifted = c + magic;
    const float f = c - (shifted - magic);
    float p = 1.5337577e-04f;
    p = p * f + 1.3399860e-03f;
    p = p * f + 9.6185198e-03f;
    p = p * f + 5.5503290e-02f;
    p = p * f + 2.4022646e-01f;
    p = p * f + 6.9314718e-01f;
    p = p * f + 1.0f;
    const uint32_t k_biased = (uint32_t)(as_bits(shifted) - as_bits(magic) + 127); /* [1, 127] */
    return p * as_float((int32_t)(k_biased << 23));
}

/* channels [0, width) of one token: every state's update, then the output accumulator. checked
   (a constant at every call, so the branch is compiled away): the decay by exp2_decay_f, for
   inference, where the ops have checked A2 <= 0; else by exp2_neg_f (the training scan, whose
   inputs are not checked) */
static inline void scan_block(int64_t width, int64_t dim, int64_t n_state, const float *delta,
                              const float *drive, const float *A2, const float *bt, const float *ct,
                              float *restrict h, float *restrict acc, const int checked) {
    for (int64_t n = 0; n < n_state; ++n) {
        const float bn = bt[n], cn = ct[n];
        const float *restrict an = A2 + n * dim;
        float *restrict hn = h + n * dim;
        for (int64_t j = 0; j < width; ++j) {
            const float x = delta[j] * an[j];
            float state = (checked ? exp2_decay_f(x) : exp2_neg_f(x)) * hn[j] + bn * drive[j];
            hn[j] = state;
            acc[j] += cn * state;
        }
    }
}

#if defined(__AVX2__) && defined(__FMA__)
#define DECAY_SCAN_16 1
/* exp2_decay_f on 8 lanes, in fewer instructions (the scan's cost): max(x, -126) gives -126 for a
   NaN x, as the scalar form, and no min(., 0) since x = delta A2 <= 0 here (the op checks A2);
   k by vroundps (nearest, as the 1.5 2^23 sum) and 2^k added to p's exponent bits, not
   multiplied (the same values on [-126, 0]; C harness: the scan 17.3 -> 15.1 us per layer) */
static inline __m256 exp2_decay8(__m256 x) {
    const __m256 c = _mm256_max_ps(x, _mm256_set1_ps(-126.0f));
    const __m256 k = _mm256_round_ps(c, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    const __m256 f = _mm256_sub_ps(c, k);
    __m256 p = _mm256_set1_ps(1.5337577e-04f);
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(1.3399860e-03f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(9.6185198e-03f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(5.5503290e-02f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(2.4022646e-01f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(6.9314718e-01f));
    p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(1.0f));
    const __m256i exponent = _mm256_slli_epi32(_mm256_cvtps_epi32(k), 23); /* k in [-126, 0] */
    return _mm256_castsi256_ps(_mm256_add_epi32(_mm256_castps_si256(p), exponent));
}

/* scan_block (checked) for 16 channels with delta, drive and the accumulators in registers (gcc
   re-loads and re-stores them for every state otherwise: it cannot rule out aliasing) */
static inline void decay_scan_16(int64_t dim, int64_t n_state, const float *delta,
                                 const float *drive, const float *A2, const float *bt,
                                 const float *ct, float *h, float *acc) {
    const __m256 d0 = _mm256_loadu_ps(delta), d1 = _mm256_loadu_ps(delta + 8);
    const __m256 r0 = _mm256_loadu_ps(drive), r1 = _mm256_loadu_ps(drive + 8);
    __m256 a0 = _mm256_loadu_ps(acc), a1 = _mm256_loadu_ps(acc + 8);
    for (int64_t n = 0; n < n_state; ++n) {
        const __m256 bn = _mm256_set1_ps(bt[n]), cn = _mm256_set1_ps(ct[n]);
        const float *an = A2 + n * dim;
        float *hn = h + n * dim;
        const __m256 e0 = exp2_decay8(_mm256_mul_ps(d0, _mm256_loadu_ps(an)));
        const __m256 e1 = exp2_decay8(_mm256_mul_ps(d1, _mm256_loadu_ps(an + 8)));
        const __m256 s0 = _mm256_fmadd_ps(e0, _mm256_loadu_ps(hn), _mm256_mul_ps(bn, r0));
        const __m256 s1 = _mm256_fmadd_ps(e1, _mm256_loadu_ps(hn + 8), _mm256_mul_ps(bn, r1));
        _mm256_storeu_ps(hn, s0);
        _mm256_storeu_ps(hn + 8, s1);
        a0 = _mm256_fmadd_ps(cn, s0, a0);
        a1 = _mm256_fmadd_ps(cn, s1, a1);
    }
    _mm256_storeu_ps(acc, a0);
    _mm256_storeu_ps(acc + 8, a1);
}
#endif

/* 1 when every value is <= 0 (none NaN): A2 = -exp(A_log)^T log2(e) of a sound file */
static inline int all_nonpositive(int64_t n, const float *values) {
    int bad = 0;
    for (int64_t i = 0; i < n; ++i) bad |= !(values[i] <= 0.0f);
    return !bad;
}

/* sum_d a[d] b[d] in BLOCK partial sums (vectorized), then their total */
static inline float dot(int64_t n, const float *restrict a, const float *restrict b) {
    float partial[BLOCK] = {0};
    int64_t i = 0;
    for (; i + BLOCK <= n; i += BLOCK)
        for (int64_t j = 0; j < BLOCK; ++j) partial[j] += a[i + j] * b[i + j];
    float total = 0.0f;
    for (; i < n; ++i) total += a[i] * b[i];
    for (int64_t j = 0; j < BLOCK; ++j) total += partial[j];
    return total;
}

/* proj rounded up to whole panels: the row stride of x_proj's outputs */
static inline int64_t padded_proj(const Shape *s) { return (s->proj + PANEL - 1) / PANEL * PANEL; }

/* scratch: u (L D), xdbl (L padded proj), h (N D), delta, drive, acc (D each) */
static size_t scratch_floats(const Shape *s) {
    return (size_t)(s->length * s->dim + s->length * padded_proj(s) + s->n_state * s->dim +
                    3 * s->dim);
}

/* x_proj (R + 2N, D) row by row (MambaInner), or as column panels (FiLMMambaLayer: one matmul) */
enum { X_PROJ_ROWS, X_PROJ_PANELS };

static void mamba_inner(const Shape *s, const float *xz, const float *conv_w, const float *conv_b,
                        const float *x_proj, int x_proj_layout, const float *dt_proj_t,
                        const float *dt_bias, const float *A2, const float *Dskip, float *y,
                        float *scratch) {
    const int64_t L = s->length, D = s->dim, K = s->kernel, N = s->n_state;
    const int64_t P = x_proj_layout == X_PROJ_PANELS ? padded_proj(s) : s->proj; /* xdbl stride */
    float *restrict u = scratch, *restrict xdbl = u + L * D, *restrict h = xdbl + L * P;
    float *restrict delta = h + N * D, *restrict drive = delta + D, *restrict acc = drive + D;
    for (int64_t b = 0; b < s->batch; ++b) {
        const float *xzb = xz + b * L * 2 * D;
        float *yb = y + b * L * D;
        for (int64_t t = 0; t < L; ++t) { /* causal depthwise conv + silu, x_proj */
            float *restrict ut = u + t * D, *restrict xt = xdbl + t * P;
            for (int64_t d = 0; d < D; ++d) ut[d] = conv_b[d];
            for (int64_t j = 0; j < K; ++j) {
                int64_t src = t - (K - 1) + j;
                if (src < 0) continue;
                const float *restrict w = conv_w + j * D, *restrict x = xzb + src * 2 * D;
                for (int64_t d = 0; d < D; ++d) ut[d] += w[d] * x[d];
            }
            for (int64_t d = 0; d < D; ++d) ut[d] = silu_f(ut[d]);
            if (x_proj_layout == X_PROJ_ROWS)
                for (int64_t p = 0; p < P; ++p) xt[p] = dot(D, ut, x_proj + p * D);
        }
        if (x_proj_layout == X_PROJ_PANELS) { /* [dt | B | C | zero padding] (L, P) */
            memset(xdbl, 0, sizeof(float) * (size_t)(L * P));
            matmul_panels(L, D, P, u, x_proj, xdbl);
        }
        memset(h, 0, sizeof(float) * (size_t)(N * D));
        for (int64_t t = 0; t < L; ++t) {
            const float *ut = u + t * D, *xt = xdbl + t * P, *zt = xzb + t * 2 * D + D;
            for (int64_t d = 0; d < D; ++d) delta[d] = dt_bias[d];
            for (int64_t r = 0; r < s->rank; ++r) {
                const float xr = xt[r];
                const float *restrict w = dt_proj_t + r * D;
                for (int64_t d = 0; d < D; ++d) delta[d] += xr * w[d];
            }
            for (int64_t d = 0; d < D; ++d) {
                delta[d] = softplus_f(delta[d]);
                drive[d] = delta[d] * ut[d];
                acc[d] = Dskip[d] * ut[d];
            }
            const float *bt = xt + s->rank, *ct = bt + N;
            int64_t d0 = 0;
            for (; d0 + BLOCK <= D; d0 += BLOCK) /* fixed width: the block stays in registers */
#ifdef DECAY_SCAN_16
                decay_scan_16(D, N, delta + d0, drive + d0, A2 + d0, bt, ct, h + d0, acc + d0);
#else
                scan_block(BLOCK, D, N, delta + d0, drive + d0, A2 + d0, bt, ct, h + d0, acc + d0,
                           1);
#endif
            if (d0 < D)
                scan_block(D - d0, D, N, delta + d0, drive + d0, A2 + d0, bt, ct, h + d0, acc + d0,
                           1);
            float *yt = yb + t * D;
            for (int64_t d = 0; d < D; ++d) yt[d] = acc[d] * silu_f(zt[d]);
        }
    }
}

/* the sum of v's 8 lanes as a tree (3 dependent adds, not 7) */
static inline float sum8(f8 v) {
    float t[8];
    memcpy(t, &v, sizeof t);
    return ((t[0] + t[4]) + (t[1] + t[5])) + ((t[2] + t[6]) + (t[3] + t[7]));
}

/* out = LayerNorm(x + bias) of one row of C: two passes (mean, then the squares about it), each
   in two 8-lane accumulators summed as a tree: the row's latency chain, not its loads, is what
   costs at C = 64..256 (16 serial adds per sum made the DP3 norms ~3x slower) */
static inline void bias_layer_norm(int64_t C, const float *restrict x, const float *restrict bias,
                                   const float *restrict gamma, const float *restrict beta,
                                   float eps, float *restrict out) {
    f8 s0 = {0}, s1 = {0};
    int64_t c = 0;
    for (; c + 16 <= C; c += 16) {
        const f8 v0 = load8(x + c) + load8(bias + c), v1 = load8(x + c + 8) + load8(bias + c + 8);
        memcpy(out + c, &v0, sizeof v0);
        memcpy(out + c + 8, &v1, sizeof v1);
        s0 += v0, s1 += v1;
    }
    float total = 0.0f;
    for (; c < C; ++c) total += (out[c] = x[c] + bias[c]);
    const float mean = (total + sum8(s0 + s1)) / (float)C;
    f8 q0 = {0}, q1 = {0};
    for (c = 0; c + 16 <= C; c += 16) {
        const f8 v0 = load8(out + c) - mean, v1 = load8(out + c + 8) - mean;
        q0 += v0 * v0, q1 += v1 * v1;
    }
    float square_total = 0.0f;
    for (; c < C; ++c) square_total += (out[c] - mean) * (out[c] - mean);
    square_total += sum8(q0 + q1);
    const float inv = 1.0f / __builtin_sqrtf(square_total / (float)C + eps);
    for (c = 0; c < C; ++c) out[c] = (out[c] - mean) * inv * gamma[c] + beta[c];
}

/* ---- the FiLM-Mamba layer -------------------------------------------------------------------- */

/* the weights of one FiLM-Mamba layer, in the layouts of the FiLMMambaLayer op */
typedef struct LayerWeights {
    const float *norm_w, *norm_b, *in_proj_p, *conv_w, *conv_b, *x_proj_p, *dt_proj_t, *dt_bias;
    const float *A2, *Dskip, *out_proj_p; /* the projections as panels */
    float eps;
} LayerWeights;

/* scratch of film_mamba_layer: normed (L H), xz (L 2D), y (L D), then mamba_inner's (batch 1) */
static size_t layer_scratch_floats(const Shape *s, int64_t H) {
    const Shape one = {1, s->length, s->dim, s->kernel, s->n_state, s->rank, s->proj};
    return (size_t)(s->length * (H + 3 * s->dim)) + scratch_floats(&one);
}

/* FastDP's FiLMMambaLayer.forward: x (B, L, H), scale = 1 + FiLM scale and shift (B, 1, H):
     h = shift + x scale,  out = h + out_proj(MambaInner(in_proj(LayerNorm(h))))  -> out (B, L, H)
   per batch row, everything in cache between the two projections */
static void film_mamba_layer(const Shape *s, int64_t H, const float *x, const float *scale,
                             const float *shift, const LayerWeights *w, float *out,
                             float *scratch) {
    const int64_t L = s->length, D = s->dim;
    const Shape one = {1, L, D, s->kernel, s->n_state, s->rank, s->proj};
    float *normed = scratch, *xz = normed + L * H, *y = xz + L * 2 * D, *work = y + L * D;
    for (int64_t b = 0; b < s->batch; ++b) {
        const float *xb = x + b * L * H, *scale_b = scale + b * H, *shift_b = shift + b * H;
        float *out_b = out + b * L * H;
        for (int64_t t = 0; t < L; ++t) {
            float *row = out_b + t * H; /* x scale, then h: the residual the projection adds to */
            for (int64_t c = 0; c < H; ++c) row[c] = xb[t * H + c] * scale_b[c];
            bias_layer_norm(H, row, shift_b, w->norm_w, w->norm_b, w->eps, normed + t * H);
            for (int64_t c = 0; c < H; ++c) row[c] += shift_b[c];
        }
        memset(xz, 0, sizeof(float) * (size_t)(L * 2 * D));
        matmul_panels(L, H, 2 * D, normed, w->in_proj_p, xz);
        mamba_inner(&one, xz, w->conv_w, w->conv_b, w->x_proj_p, X_PROJ_PANELS, w->dt_proj_t,
                    w->dt_bias, w->A2, w->Dskip, y, work);
        matmul_panels(L, D, H, y, w->out_proj_p, out_b);
    }
}

/* FastDP's head conv1d over the L tokens of each batch row, "same" padding (K odd, pad K / 2):
   windows[t] = [x_{t - pad}, ..., x_{t + pad}] (zeros outside, (L, K H)), then
   y = bias + windows weight, weight (K H, H_out) as column panels; x (B, L, H) -> y (B, L, H_out) */
static void head_conv(int64_t B, int64_t L, int64_t H, int64_t K, int64_t H_out, const float *x,
                      const float *weight_p, const float *bias, float *y, float *windows) {
    const int64_t pad = K / 2;
    for (int64_t b = 0; b < B; ++b) {
        const float *xb = x + b * L * H;
        float *yb = y + b * L * H_out;
        for (int64_t t = 0; t < L; ++t) {
            for (int64_t j = 0; j < K; ++j) {
                const int64_t src = t + j - pad;
                float *window = windows + (t * K + j) * H;
                if (src >= 0 && src < L)
                    memcpy(window, xb + src * H, sizeof(float) * (size_t)H);
                else
                    memset(window, 0, sizeof(float) * (size_t)H);
            }
            memcpy(yb + t * H_out, bias, sizeof(float) * (size_t)H_out);
        }
        matmul_panels(L, K * H, H_out, windows, weight_p, yb);
    }
}

/* ---- the denoiser's tail: head and DDIM step ---------------------------------------------------- */

/* the weights of FastDPBackbone.head_out, in the DenoiserHead op's layouts */
typedef struct HeadWeights {
    const float *norm_w, *norm_b, *conv_p, *conv_b, *head_w, *head_b; /* conv_p: panels */
    float eps;
    int64_t kernel, conv_out, actions;
} HeadWeights;

/* scratch of denoiser_head: zeros (H), normed (L H), windows (L K H), conv (L H_c) */
static size_t head_scratch_floats(int64_t L, int64_t H, const HeadWeights *w) {
    return (size_t)(H + L * H + L * w->kernel * H + L * w->conv_out);
}

/* FastDPBackbone.head_out: x (B, L, H) -> y (B, L, A) = head(mish(head_conv(LayerNorm(x)))) */
static void denoiser_head(int64_t B, int64_t L, int64_t H, const float *x, const HeadWeights *w,
                          float *y, float *scratch) {
    const int64_t Hc = w->conv_out, A = w->actions;
    float *zeros = scratch, *normed = zeros + H, *windows = normed + L * H;
    float *conv = windows + L * w->kernel * H;
    memset(zeros, 0, sizeof(float) * (size_t)H);
    for (int64_t b = 0; b < B; ++b) {
        for (int64_t t = 0; t < L; ++t)
            bias_layer_norm(H, x + (b * L + t) * H, zeros, w->norm_w, w->norm_b, w->eps,
                            normed + t * H);
        head_conv(1, L, H, w->kernel, Hc, normed, w->conv_p, w->conv_b, conv, windows);
        for (int64_t i = 0; i < L * Hc; ++i) conv[i] = mish_f(conv[i]);
        float *yb = y + b * L * A;
        for (int64_t t = 0; t < L; ++t) memcpy(yb + t * A, w->head_b, sizeof(float) * (size_t)A);
        matmul_edge(L, A, Hc, conv, Hc, w->head_w, A, yb, A); /* (H_c, A): a few actions */
    }
}

/* DDIMScheduler.step (eta = 0) of n values: c = (sqrt(abar_t), sqrt(1 - abar_t), sqrt(abar_prev),
   sqrt(1 - abar_prev), clip range (inf: no clip), prediction (0 sample, 1 epsilon)), the op
   checks a_t, b_t > 0 and the rest. As torch: x0 and eps from the model output, x0 clipped (NaN
   stays NaN), eps from the unclipped x0. */
static void ddim_step(int64_t n, const float *model_output, const float *sample, const float *c,
                      float *out) {
    const float a_t = c[0], b_t = c[1], a_prev = c[2], b_prev = c[3], clip = c[4];
    const int epsilon = c[5] != 0.0f;
    for (int64_t i = 0; i < n; ++i) {
        const float m = model_output[i], s = sample[i];
        float x0 = epsilon ? (s - b_t * m) / a_t : m;
        const float eps = epsilon ? m : (s - a_t * m) / b_t;
        x0 = x0 < -clip ? -clip : (x0 > clip ? clip : x0);
        out[i] = a_prev * x0 + b_prev * eps;
    }
}

#endif /* FASTDP_KERNELS_H */
