/* fastdp's fused selective scan: one onnxruntime custom op per Mamba block.
 *
 * Op "SelectiveScan" in domain "ai.fastdp", float32, batch-major token-major layout:
 *   inputs  u (B, L, D), delta (B, L, D) before softplus (bias included), A (N, D) = -exp(A_log)^T,
 *           Bm (B, L, N), Cm (B, L, N), Dskip (D), z (B, L, D)
 *   output  y (B, L, D) = (sum_n Cm[t, n] h_t[n, :] + Dskip u_t) * silu(z_t)
 *           with h_t = exp(delta_t A) * h_{t-1} + Bm_t delta_t u_t,  h_{-1} = 0,
 *           delta_t = softplus(delta input)        (mamba_ssm.selective_scan_ref's semantics)
 *
 * The state (N x D floats) stays in cache for the whole sequence, and every token is one pass over
 * it; the stock-op graph spends ~30 nodes and ~10 passes over an (L, N, D) tensor on the same work
 * (docs/deployment.md). exp, log and silu are written out branch-free so that the compiler
 * vectorizes the loops over D; they agree with libm to a few float32 ulps.
 *
 * onnxruntime's C API is reached through its function table: we use only entries of its first
 * block (API version 1), which onnxruntime keeps frozen, by their position, and declare an
 * OrtCustomOp of struct version 1, so onnxruntime reads none of the fields later versions added.
 */
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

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
#define N_INPUTS 7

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

/* e^x = 2^k e^r with |r| <= ln2 / 2 and e^r from its Taylor series up to r^7 (relative error
   < 1e-8); x is clamped to [-87, 88], where 2^k stays a normal float. */
static inline float exp_f(float x) {
    x = x < -87.0f ? -87.0f : x;
    x = x > 88.0f ? 88.0f : x;
    float k = __builtin_floorf(x * 1.44269504f + 0.5f);
    float r = x - k * 0.693145751953125f - k * 1.428606765330187e-06f; /* ln2 in two parts */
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

/* ---- the scan --------------------------------------------------------------------------------- */

enum { BLOCK = 16 }; /* channels per register block: one AVX-512 vector */

/* channels [d0, d0 + width) of token t: the state update of every n, then the output */
static inline void scan_block(int64_t width, int64_t dim, int64_t n_state, const float *delta,
                              const float *drive, const float *A, const float *bt, const float *ct,
                              float *restrict h, float *restrict acc) {
    for (int64_t n = 0; n < n_state; ++n) {
        const float bn = bt[n], cn = ct[n];
        const float *restrict an = A + n * dim;
        float *restrict hn = h + n * dim;
        for (int64_t j = 0; j < width; ++j) {
            float state = exp_f(delta[j] * an[j]) * hn[j] + bn * drive[j];
            hn[j] = state;
            acc[j] += cn * state;
        }
    }
}

static void selective_scan(int64_t batch, int64_t length, int64_t dim, int64_t n_state,
                           const float *u, const float *delta_in, const float *A, const float *Bm,
                           const float *Cm, const float *Dskip, const float *z, float *y,
                           float *restrict h, float *restrict delta, float *restrict drive,
                           float *restrict acc) {
    for (int64_t b = 0; b < batch; ++b) {
        memset(h, 0, sizeof(float) * (size_t)(n_state * dim));
        for (int64_t t = 0; t < length; ++t) {
            int64_t row = (b * length + t) * dim, srow = (b * length + t) * n_state;
            const float *ut = u + row, *dt = delta_in + row, *zt = z + row;
            for (int64_t d = 0; d < dim; ++d) {
                delta[d] = softplus_f(dt[d]);
                drive[d] = delta[d] * ut[d];
                acc[d] = Dskip[d] * ut[d];
            }
            int64_t d0 = 0;
            for (; d0 + BLOCK <= dim; d0 += BLOCK) /* fixed width: the block stays in registers */
                scan_block(BLOCK, dim, n_state, delta + d0, drive + d0, A + d0, Bm + srow,
                           Cm + srow, h + d0, acc + d0);
            if (d0 < dim)
                scan_block(dim - d0, dim, n_state, delta + d0, drive + d0, A + d0, Bm + srow,
                           Cm + srow, h + d0, acc + d0);
            float *yt = y + row;
            for (int64_t d = 0; d < dim; ++d) yt[d] = acc[d] * silu_f(zt[d]);
        }
    }
}

/* ---- onnxruntime glue ------------------------------------------------------------------------- */

typedef struct Kernel {
    float *scratch; /* h (N D), delta, drive, acc (D each) */
    size_t capacity;
} Kernel;

static int tensor_dims(const void *value, int64_t *dims, size_t max_dims) {
    void *info = NULL;
    size_t count = 0;
    if (((TypeAndShapeFn)ort[API_GET_TENSOR_TYPE_AND_SHAPE])(value, &info)) return -1;
    int ok = !((DimsCountFn)ort[API_GET_DIMENSIONS_COUNT])(info, &count) && count <= max_dims &&
             !((DimsFn)ort[API_GET_DIMENSIONS])(info, dims, count);
    ((ReleaseFn)ort[API_RELEASE_TENSOR_TYPE_AND_SHAPE_INFO])(info);
    return ok ? (int)count : -1;
}

static void kernel_compute(void *kernel_ptr, void *context) {
    Kernel *kernel = (Kernel *)kernel_ptr;
    const void *inputs[N_INPUTS];
    const float *data[N_INPUTS];
    int64_t dims[N_INPUTS][4];
    for (size_t i = 0; i < N_INPUTS; ++i) {
        void *ptr = NULL;
        if (((GetInputFn)ort[API_KERNEL_CONTEXT_GET_INPUT])(context, i, &inputs[i])) return;
        if (((MutableDataFn)ort[API_GET_TENSOR_MUTABLE_DATA])((void *)inputs[i], &ptr)) return;
        data[i] = (const float *)ptr;
    }
    /* shapes: u, delta, z (B, L, D); A (N, D); Bm, Cm (B, L, N); Dskip (D) */
    if (tensor_dims(inputs[0], dims[0], 4) != 3 || tensor_dims(inputs[2], dims[2], 4) != 2) return;
    int64_t batch = dims[0][0], length = dims[0][1], dim = dims[0][2], n_state = dims[2][0];
    if (dims[2][1] != dim) return;
    size_t need = (size_t)(n_state * dim + 3 * dim);
    if (need > kernel->capacity) {
        float *grown = (float *)realloc(kernel->scratch, need * sizeof(float));
        if (!grown) return;
        kernel->scratch = grown;
        kernel->capacity = need;
    }
    void *output = NULL, *out_ptr = NULL;
    if (((GetOutputFn)ort[API_KERNEL_CONTEXT_GET_OUTPUT])(context, 0, dims[0], 3, &output)) return;
    if (((MutableDataFn)ort[API_GET_TENSOR_MUTABLE_DATA])(output, &out_ptr)) return;
    float *h = kernel->scratch;
    selective_scan(batch, length, dim, n_state, data[0], data[1], data[2], data[3], data[4],
                   data[5], data[6], (float *)out_ptr, h, h + n_state * dim,
                   h + n_state * dim + dim, h + n_state * dim + 2 * dim);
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

static const char *op_name(const OrtCustomOp *op) { (void)op; return "SelectiveScan"; }
static const char *op_provider(const OrtCustomOp *op) { (void)op; return "CPUExecutionProvider"; }
static int float_type(const OrtCustomOp *op, size_t i) { (void)op, (void)i; return TENSOR_FLOAT; }
static size_t n_inputs(const OrtCustomOp *op) { (void)op; return N_INPUTS; }
static size_t n_outputs(const OrtCustomOp *op) { (void)op; return 1; }

static int zero(const OrtCustomOp *op, size_t i) { (void)op, (void)i; return 0; } /* required, default memory */
static int one(const OrtCustomOp *op) { (void)op; return 1; }
static int last_version(const OrtCustomOp *op) { (void)op; return 0x7fffffff; }
static size_t no_pairs(int **in, int **out) { *in = NULL, *out = NULL; return 0; }
static void release_pairs(int *in, int *out) { (void)in, (void)out; }

static const OrtCustomOp scan_op = {
    1, create_kernel, op_name, op_provider, float_type, n_inputs,
    float_type, n_outputs, kernel_compute, kernel_destroy,
    zero, zero, zero, one, one, one, one,
    NULL, NULL, NULL,
    one, last_version, no_pairs, release_pairs, no_pairs, release_pairs,
};

/* the entry point onnxruntime calls from SessionOptions.register_custom_ops_library */
__attribute__((visibility("default"))) OrtStatus *RegisterCustomOps(void *options,
                                                                     const OrtApiBase *base) {
    ort = base->GetApi(1);
    void *domain = NULL;
    OrtStatus *status = ((CreateDomainFn)ort[API_CREATE_CUSTOM_OP_DOMAIN])("ai.fastdp", &domain);
    if (!status) status = ((DomainAddFn)ort[API_CUSTOM_OP_DOMAIN_ADD])(domain, &scan_op);
    if (!status) status = ((AddDomainFn)ort[API_ADD_CUSTOM_OP_DOMAIN])(options, domain);
    return status;
}
