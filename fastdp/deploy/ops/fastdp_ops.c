/* fastdp's fused Mamba block: one onnxruntime custom op between in_proj and out_proj.
 *
 * Op "MambaInner" in domain "ai.fastdp" (the part of a Mamba block that mamba_ssm's
 * mamba_inner_fn fuses on GPUs, without the two big projections), float32:
 *   inputs  xz (B, L, 2D)   in_proj output: u | z
 *           conv_w (K, D), conv_b (D)            depthwise causal conv, kernel K, transposed
 *           x_proj (R + 2N, D)                   x_proj weight
 *           dt_proj_t (R, D), dt_bias (D)        dt_proj weight, transposed, and bias
 *           A2 (N, D) = -exp(A_log)^T log2(e)    the state matrix in base 2
 *           Dskip (D)
 *   output  y (B, L, D), the input of out_proj:
 *           u = silu(conv(xz[..., :D])),  [dt | B | C] = u x_proj^T,
 *           delta = softplus(dt dt_proj_t + dt_bias),
 *           h_t = 2^(delta_t A2) h_{t-1} + B_t delta_t u_t  (h_{-1} = 0),
 *           y_t = (C_t h_t + Dskip u_t) silu(z_t)       (mamba_ssm.selective_scan_ref's semantics)
 *
 * The stock-op graph spends ~40 nodes and ~10 passes over an (L, N, D) tensor per block on this
 * (docs/deployment.md); here the state (N x D floats) stays in cache, one pass per token. exp2,
 * log and silu are written out branch-free so that the compiler vectorizes the loops over D;
 * they agree with libm to a few float32 ulps.
 *
 * onnxruntime's C API is reached through its function table: we use only entries of its first
 * block (API version 1), which onnxruntime keeps frozen, by their position.
 */
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#define FLUSH_DENORMALS 1
#endif

typedef void OrtStatus; /* NULL means success */

/* positions in onnxruntime's OrtApi function table (the frozen version-1 block) */
enum {
    API_CREATE_CUSTOM_OP_DOMAIN = 26,
    API_CUSTOM_OP_DOMAIN_ADD = 27,
    API_ADD_CUSTOM_OP_DOMAIN = 28,
    API_GET_TENSOR_MUTABLE_DATA = 51,
    API_GET_DIMENSIONS_COUNT = 61,
    API_GET_DIMENSIONS = 62,
    API_GET_TENSOR_TYPE_AND_SHAPE = 65,
    API_KERNEL_CONTEXT_GET_INPUT = 90,
    API_KERNEL_CONTEXT_GET_OUTPUT = 91,
    API_RELEASE_TENSOR_TYPE_AND_SHAPE_INFO = 99,
};

typedef void *const *OrtApiTable;

typedef struct OrtApiBase {
    OrtApiTable (*GetApi)(uint32_t version);
    const char *(*GetVersionString)(void);
} OrtApiBase;

typedef struct OrtCustomOp {
    uint32_t version;
    void *(*CreateKernel)(const struct OrtCustomOp *op, const void *api, const void *info);
    const char *(*GetName)(const struct OrtCustomOp *op);
    const char *(*GetExecutionProviderType)(const struct OrtCustomOp *op);
    int (*GetInputType)(const struct OrtCustomOp *op, size_t index);
    size_t (*GetInputTypeCount)(const struct OrtCustomOp *op);
    int (*GetOutputType)(const struct OrtCustomOp *op, size_t index);
    size_t (*GetOutputTypeCount)(const struct OrtCustomOp *op);
    void (*KernelCompute)(void *kernel, void *context);
    void (*KernelDestroy)(void *kernel);
    /* fields of later struct versions: onnxruntime 1.32 reads some of them whatever the version */
    int (*GetInputCharacteristic)(const struct OrtCustomOp *op, size_t index);
    int (*GetOutputCharacteristic)(const struct OrtCustomOp *op, size_t index);
    int (*GetInputMemoryType)(const struct OrtCustomOp *op, size_t index);
    int (*GetVariadicInputMinArity)(const struct OrtCustomOp *op);
    int (*GetVariadicInputHomogeneity)(const struct OrtCustomOp *op);
    int (*GetVariadicOutputMinArity)(const struct OrtCustomOp *op);
    int (*GetVariadicOutputHomogeneity)(const struct OrtCustomOp *op);
    void *CreateKernelV2, *KernelComputeV2, *InferOutputShapeFn; /* NULL: not provided */
    int (*GetStartVersion)(const struct OrtCustomOp *op);
    int (*GetEndVersion)(const struct OrtCustomOp *op);
    size_t (*GetMayInplace)(int **input_index, int **output_index);
    void (*ReleaseMayInplace)(int *input_index, int *output_index);
    size_t (*GetAliasMap)(int **input_index, int **output_index);
    void (*ReleaseAliasMap)(int *input_index, int *output_index);
} OrtCustomOp;

#define TENSOR_FLOAT 1 /* ONNX_TENSOR_ELEMENT_DATA_TYPE_FLOAT */

typedef OrtStatus *(*CreateDomainFn)(const char *, void **);
typedef OrtStatus *(*DomainAddFn)(void *, const OrtCustomOp *);
typedef OrtStatus *(*AddDomainFn)(void *, void *);
typedef OrtStatus *(*MutableDataFn)(void *, void **);
typedef OrtStatus *(*DimsCountFn)(const void *, size_t *);
typedef OrtStatus *(*DimsFn)(const void *, int64_t *, size_t);
typedef OrtStatus *(*TypeAndShapeFn)(const void *, void **);
typedef OrtStatus *(*GetInputFn)(const void *, size_t, const void **);
typedef OrtStatus *(*GetOutputFn)(void *, size_t, const int64_t *, size_t, void **);
typedef void (*ReleaseFn)(void *);

static OrtApiTable ort;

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

/* e^x with x clamped to [-87, 88]: k = round(x / ln2), r = x - k ln2 */
static inline float exp_f(float x) {
    x = x < -87.0f ? -87.0f : x;
    x = x > 88.0f ? 88.0f : x;
    float k = __builtin_floorf(x * 1.44269504f + 0.5f);
    /* ln2 in two parts, so that r keeps its precision for large k */
    return scaled_exp(k, x - k * 0.693145751953125f - k * 1.428606765330187e-06f);
}

/* 2^x for x <= 0 (the decays), clamped at -126: k = round(x), r = (x - k) ln2 */
static inline float exp2_neg_f(float x) {
    x = x < -126.0f ? -126.0f : x;
    float k = __builtin_floorf(x + 0.5f);
    return scaled_exp(k, (x - k) * 0.693147181f);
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

/* ---- the block ------------------------------------------------------------------------------ */

enum { BLOCK = 16 }; /* channels per register block: one AVX-512 vector */

typedef struct Shape {
    int64_t batch, length, dim, kernel, n_state, rank, proj; /* proj = rank + 2 n_state */
} Shape;

/* channels [0, width) of one token: every state's update, then the output accumulator */
static inline void scan_block(int64_t width, int64_t dim, int64_t n_state, const float *delta,
                              const float *drive, const float *A2, const float *bt, const float *ct,
                              float *restrict h, float *restrict acc) {
    for (int64_t n = 0; n < n_state; ++n) {
        const float bn = bt[n], cn = ct[n];
        const float *restrict an = A2 + n * dim;
        float *restrict hn = h + n * dim;
        for (int64_t j = 0; j < width; ++j) {
            float state = exp2_neg_f(delta[j] * an[j]) * hn[j] + bn * drive[j];
            hn[j] = state;
            acc[j] += cn * state;
        }
    }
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

/* scratch: u (L D), xdbl (L proj), h (N D), delta, drive, acc (D each) */
static size_t scratch_floats(const Shape *s) {
    return (size_t)(s->length * s->dim + s->length * s->proj + s->n_state * s->dim + 3 * s->dim);
}

static void mamba_inner(const Shape *s, const float *xz, const float *conv_w, const float *conv_b,
                        const float *x_proj, const float *dt_proj_t, const float *dt_bias,
                        const float *A2, const float *Dskip, float *y, float *scratch) {
    const int64_t L = s->length, D = s->dim, K = s->kernel, N = s->n_state, P = s->proj;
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
            for (int64_t p = 0; p < P; ++p) xt[p] = dot(D, ut, x_proj + p * D);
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
                scan_block(BLOCK, D, N, delta + d0, drive + d0, A2 + d0, bt, ct, h + d0, acc + d0);
            if (d0 < D)
                scan_block(D - d0, D, N, delta + d0, drive + d0, A2 + d0, bt, ct, h + d0, acc + d0);
            float *yt = yb + t * D;
            for (int64_t d = 0; d < D; ++d) yt[d] = acc[d] * silu_f(zt[d]);
        }
    }
}

/* out = LayerNorm(x + bias) of one row of C: partial sums in BLOCK lanes (vectorized) */
static inline void bias_layer_norm(int64_t C, const float *restrict x, const float *restrict bias,
                                   const float *restrict gamma, const float *restrict beta,
                                   float eps, float *restrict out) {
    float partial[BLOCK] = {0}, total = 0.0f;
    int64_t c = 0;
    for (; c + BLOCK <= C; c += BLOCK)
        for (int64_t j = 0; j < BLOCK; ++j) partial[j] += (out[c + j] = x[c + j] + bias[c + j]);
    for (; c < C; ++c) total += (out[c] = x[c] + bias[c]);
    for (int64_t j = 0; j < BLOCK; ++j) total += partial[j];
    const float mean = total / (float)C;
    float squares[BLOCK] = {0}, square_total = 0.0f;
    for (c = 0; c + BLOCK <= C; c += BLOCK)
        for (int64_t j = 0; j < BLOCK; ++j) {
            const float v = out[c + j] - mean;
            squares[j] += v * v;
        }
    for (; c < C; ++c) square_total += (out[c] - mean) * (out[c] - mean);
    for (int64_t j = 0; j < BLOCK; ++j) square_total += squares[j];
    const float inv = 1.0f / __builtin_sqrtf(square_total / (float)C + eps);
    for (c = 0; c < C; ++c) out[c] = (out[c] - mean) * inv * gamma[c] + beta[c];
}

/* ---- onnxruntime glue ------------------------------------------------------------------------- */

typedef struct Kernel {
    float *scratch;
    size_t capacity;
} Kernel;

static float *scratch(Kernel *kernel, size_t floats) {
    if (floats > kernel->capacity) {
        float *grown = (float *)realloc(kernel->scratch, floats * sizeof(float));
        if (!grown) return NULL;
        kernel->scratch = grown;
        kernel->capacity = floats;
    }
    return kernel->scratch;
}

static int tensor_dims(const void *value, int64_t *dims, size_t max_dims) {
    void *info = NULL;
    size_t count = 0;
    if (((TypeAndShapeFn)ort[API_GET_TENSOR_TYPE_AND_SHAPE])(value, &info)) return -1;
    int ok = !((DimsCountFn)ort[API_GET_DIMENSIONS_COUNT])(info, &count) && count <= max_dims &&
             !((DimsFn)ort[API_GET_DIMENSIONS])(info, dims, count);
    ((ReleaseFn)ort[API_RELEASE_TENSOR_TYPE_AND_SHAPE_INFO])(info);
    return ok ? (int)count : -1;
}

#define MAX_INPUTS 8
#define MAX_DIMS 4

typedef struct Inputs {
    const float *data[MAX_INPUTS];
    int64_t dims[MAX_INPUTS][MAX_DIMS];
    int rank[MAX_INPUTS];
} Inputs;

static int read_inputs(void *context, size_t count, Inputs *in) {
    for (size_t i = 0; i < count; ++i) {
        const void *value = NULL;
        void *ptr = NULL;
        if (((GetInputFn)ort[API_KERNEL_CONTEXT_GET_INPUT])(context, i, &value)) return 0;
        if (((MutableDataFn)ort[API_GET_TENSOR_MUTABLE_DATA])((void *)value, &ptr)) return 0;
        in->data[i] = (const float *)ptr;
        in->rank[i] = tensor_dims(value, in->dims[i], MAX_DIMS);
        if (in->rank[i] < 0) return 0;
    }
    return 1;
}

static float *output(void *context, const int64_t *dims, size_t rank) {
    void *value = NULL, *ptr = NULL;
    if (((GetOutputFn)ort[API_KERNEL_CONTEXT_GET_OUTPUT])(context, 0, dims, rank, &value)) return NULL;
    if (((MutableDataFn)ort[API_GET_TENSOR_MUTABLE_DATA])(value, &ptr)) return NULL;
    return (float *)ptr;
}

/* every op: subnormal floats (below 1.2e-38) as zero while it runs, since on x86 they make the
   vector exp/silu several times slower; the caller's mode is restored after */
#ifdef FLUSH_DENORMALS
#define FLUSHED(call)                                                                              \
    do {                                                                                           \
        const unsigned int mode = _mm_getcsr();                                                    \
        _mm_setcsr(mode | 0x8040); /* FTZ | DAZ */                                                 \
        call;                                                                                      \
        _mm_setcsr(mode);                                                                          \
    } while (0)
#else
#define FLUSHED(call) call
#endif

static void mamba_inner_compute(void *kernel_ptr, void *context) {
    Inputs in;
    if (!read_inputs(context, 8, &in)) return;
    const int64_t *xz = in.dims[0], *conv = in.dims[1], *proj = in.dims[3], *A = in.dims[6];
    if (in.rank[0] != 3 || in.rank[1] != 2 || in.rank[3] != 2 || in.rank[6] != 2) return;
    Shape s = {xz[0], xz[1], xz[2] / 2, conv[0], A[0], proj[0] - 2 * A[0], proj[0]};
    if (conv[1] != s.dim || proj[1] != s.dim || A[1] != s.dim || s.rank < 1) return;
    float *work = scratch((Kernel *)kernel_ptr, scratch_floats(&s));
    int64_t out_dims[3] = {s.batch, s.length, s.dim};
    float *y = output(context, out_dims, 3);
    if (!work || !y) return;
    FLUSHED(mamba_inner(&s, in.data[0], in.data[1], in.data[2], in.data[3], in.data[4],
                        in.data[5], in.data[6], in.data[7], y, work));
}

/* PointNormRelu: x (M, C), bias, gamma, beta (C), eps (1) -> relu(LayerNorm(x + bias)) (M, C) */
static void point_norm_relu_compute(void *kernel_ptr, void *context) {
    (void)kernel_ptr;
    Inputs in;
    if (!read_inputs(context, 5, &in) || in.rank[0] != 2) return;
    const int64_t rows = in.dims[0][0], C = in.dims[0][1];
    float *y = output(context, in.dims[0], 2);
    if (!y) return;
    const float eps = in.data[4][0];
    for (int64_t r = 0; r < rows; ++r) {
        float *out = y + r * C;
        bias_layer_norm(C, in.data[0] + r * C, in.data[1], in.data[2], in.data[3], eps, out);
        for (int64_t c = 0; c < C; ++c) out[c] = out[c] > 0.0f ? out[c] : 0.0f;
    }
}

/* PointNormMaxRelu: x (F, P, C), bias, gamma, beta (C), eps (1)
   -> relu(max over the P points of LayerNorm(x + bias)) (F, C): DP3's last layer and pooling */
static void point_norm_max_relu_compute(void *kernel_ptr, void *context) {
    Inputs in;
    if (!read_inputs(context, 5, &in) || in.rank[0] != 3) return;
    const int64_t frames = in.dims[0][0], points = in.dims[0][1], C = in.dims[0][2];
    const int64_t out_dims[2] = {frames, C};
    float *y = output(context, out_dims, 2), *row = scratch((Kernel *)kernel_ptr, (size_t)C);
    if (!y || !row) return;
    const float eps = in.data[4][0];
    for (int64_t f = 0; f < frames; ++f) {
        float *out = y + f * C;
        for (int64_t p = 0; p < points; ++p) {
            bias_layer_norm(C, in.data[0] + (f * points + p) * C, in.data[1], in.data[2],
                            in.data[3], eps, p == 0 ? out : row);
            if (p > 0)
                for (int64_t c = 0; c < C; ++c) out[c] = row[c] > out[c] ? row[c] : out[c];
        }
        for (int64_t c = 0; c < C; ++c) out[c] = out[c] > 0.0f ? out[c] : 0.0f;
    }
}

static void *create_kernel(const OrtCustomOp *op, const void *api, const void *info) {
    (void)op, (void)api, (void)info;
    return calloc(1, sizeof(Kernel));
}

static void kernel_destroy(void *kernel_ptr) {
    Kernel *kernel = (Kernel *)kernel_ptr;
    if (kernel) free(kernel->scratch);
    free(kernel);
}

/* an op: the OrtCustomOp onnxruntime sees, then what its callbacks look up */
typedef struct FastdpOp {
    OrtCustomOp base; /* first: onnxruntime's op pointer is the FastdpOp's */
    const char *name;
    size_t n_inputs;
} FastdpOp;

static const char *op_name(const OrtCustomOp *op) { return ((const FastdpOp *)op)->name; }
static size_t n_inputs(const OrtCustomOp *op) { return ((const FastdpOp *)op)->n_inputs; }
static const char *op_provider(const OrtCustomOp *op) { (void)op; return "CPUExecutionProvider"; }
static int float_type(const OrtCustomOp *op, size_t i) { (void)op, (void)i; return TENSOR_FLOAT; }
static size_t n_outputs(const OrtCustomOp *op) { (void)op; return 1; }
static int zero(const OrtCustomOp *op, size_t i) { (void)op, (void)i; return 0; } /* required, default memory */
static int one(const OrtCustomOp *op) { (void)op; return 1; }
static int last_version(const OrtCustomOp *op) { (void)op; return 0x7fffffff; }
static size_t no_pairs(int **in, int **out) { *in = NULL, *out = NULL; return 0; }
static void release_pairs(int *in, int *out) { (void)in, (void)out; }

#define FASTDP_OP(op_name_, inputs_, compute_)                                                     \
    {{1, create_kernel, op_name, op_provider, float_type, n_inputs, float_type, n_outputs,         \
      compute_, kernel_destroy, zero, zero, zero, one, one, one, one, NULL, NULL, NULL, one,       \
      last_version, no_pairs, release_pairs, no_pairs, release_pairs},                             \
     op_name_, inputs_}

static const FastdpOp ops[] = {
    FASTDP_OP("MambaInner", 8, mamba_inner_compute),
    FASTDP_OP("PointNormRelu", 5, point_norm_relu_compute),
    FASTDP_OP("PointNormMaxRelu", 5, point_norm_max_relu_compute),
};

/* the entry point onnxruntime calls from SessionOptions.register_custom_ops_library */
__attribute__((visibility("default"))) OrtStatus *RegisterCustomOps(void *options,
                                                                     const OrtApiBase *base) {
    ort = base->GetApi(1);
    void *domain = NULL;
    OrtStatus *status = ((CreateDomainFn)ort[API_CREATE_CUSTOM_OP_DOMAIN])("ai.fastdp", &domain);
    for (size_t i = 0; !status && i < sizeof ops / sizeof ops[0]; ++i)
        status = ((DomainAddFn)ort[API_CUSTOM_OP_DOMAIN_ADD])(domain, &ops[i].base);
    if (!status) status = ((AddDomainFn)ort[API_ADD_CUSTOM_OP_DOMAIN])(options, domain);
    return status;
}
