/* fastdp's onnxruntime custom ops (domain "ai.fastdp"), float32; the kernels are in kernels.h.
 *
 * Op "FiLMMambaLayer" (what `fastdp export --fused-scan` writes): a whole FiLMMambaLayer,
 *   inputs  x (B, L, H); scale = 1 + FiLM scale, shift (B, 1, H); norm_w, norm_b (H), eps (1);
 *           in_proj_p, x_proj_p, out_proj_p: the projections' (in, out) weights as column panels
 *           (ceil(out / 24), in, 24), zero-padded; the other weights as MambaInner's below
 *   output  h + out_proj(MambaInner(in_proj(LayerNorm(h)))), h = shift + x scale  (B, L, H)
 *
 * Op "MambaInner" (exports from before FiLMMambaLayer; still registered) (the part of a Mamba block that mamba_ssm's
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
 * (docs/deployment.md); here the state (N x D floats) stays in cache, one pass per token. A2 must
 * be <= 0 (checked per call): the decays' exp2 relies on it. Also PointNormRelu and
 * PointNormMaxRelu (the DP3 encoder's norms, below). exp2,
 * log and silu are written out branch-free so that the compiler vectorizes the loops over D;
 * they agree with libm to a few float32 ulps.
 *
 * onnxruntime's C API is reached through its function table by position (onnxruntime never moves
 * an entry once a version ships; the positions are those of onnxruntime_c_api.cc's table). We ask
 * for API version ORT_API (onnxruntime 1.20) and refuse an older runtime with a clear status; the
 * ops are OrtCustomOp structs of that same version, every field of it filled, and use the V2
 * kernel entry points, so that every failure (a malformed or hostile file: wrong rank or size of
 * any input) comes back to onnxruntime as an error status naming the node, never as a crash, an
 * out-of-bounds read or an unwritten output. Kernels hold no mutable state: the scratch memory
 * is allocated per call, so one session may run from several threads at once.
 */
#include <stddef.h>
#include <stdio.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#define FLUSH_DENORMALS 1
#endif

typedef void OrtStatus; /* NULL means success */

#define ORT_API 20 /* the OrtApi and OrtCustomOp version we request and declare */

/* positions in onnxruntime's OrtApi function table (entry index = position, frozen per version) */
enum {
    API_CREATE_STATUS = 0,
    API_CREATE_CUSTOM_OP_DOMAIN = 26,
    API_CUSTOM_OP_DOMAIN_ADD = 27,
    API_ADD_CUSTOM_OP_DOMAIN = 28,
    API_GET_TENSOR_MUTABLE_DATA = 51,
    API_GET_DIMENSIONS_COUNT = 61,
    API_GET_DIMENSIONS = 62,
    API_GET_TENSOR_TYPE_AND_SHAPE = 65,
    API_KERNEL_CONTEXT_GET_INPUT_COUNT = 88,
    API_KERNEL_CONTEXT_GET_INPUT = 90,
    API_KERNEL_CONTEXT_GET_OUTPUT = 91,
    API_RELEASE_TENSOR_TYPE_AND_SHAPE_INFO = 99,
    API_KERNEL_INFO_GET_INPUT_COUNT = 230,     /* version 14 */
    API_KERNEL_INFO_GET_NODE_NAME = 244,       /* version 15 */
    API_KERNEL_INFO_GET_CONSTANT_INPUT = 249,  /* version 15 */
};
enum { ORT_FAIL = 1, ORT_INVALID_ARGUMENT = 2 }; /* OrtErrorCode */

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
    int (*GetInputCharacteristic)(const struct OrtCustomOp *op, size_t index);
    int (*GetOutputCharacteristic)(const struct OrtCustomOp *op, size_t index);
    int (*GetInputMemoryType)(const struct OrtCustomOp *op, size_t index);
    int (*GetVariadicInputMinArity)(const struct OrtCustomOp *op);
    int (*GetVariadicInputHomogeneity)(const struct OrtCustomOp *op);
    int (*GetVariadicOutputMinArity)(const struct OrtCustomOp *op);
    int (*GetVariadicOutputHomogeneity)(const struct OrtCustomOp *op);
    OrtStatus *(*CreateKernelV2)(const struct OrtCustomOp *op, const void *api, const void *info,
                                 void **kernel);
    OrtStatus *(*KernelComputeV2)(void *kernel, void *context);
    void *InferOutputShapeFn; /* NULL: onnxruntime infers nothing (the export writes the shapes) */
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
typedef OrtStatus *(*CreateStatusFn)(int, const char *);
typedef OrtStatus *(*ContextCountFn)(const void *, size_t *);
typedef OrtStatus *(*InfoCountFn)(const void *, size_t *);
typedef OrtStatus *(*ConstantInputFn)(const void *, size_t, int *, const void **);
typedef OrtStatus *(*NodeNameFn)(const void *, char *, size_t *);

/* written once by RegisterCustomOps, before any kernel exists; read-only after */
static OrtApiTable ort;

#include "kernels.h" /* the math and the blocks */

/* ---- onnxruntime glue ------------------------------------------------------------------------- */

#define MAX_INPUTS 16
#define MAX_DIMS 4
#define MAX_SIZE ((int64_t)1 << 24) /* per dimension: keeps every product below 2^48 */

struct FastdpOp;

/* the inputs of one call (rank -1: not known, at kernel creation for a non-constant input) */
typedef struct Inputs {
    const float *data[MAX_INPUTS];
    int64_t dims[MAX_INPUTS][MAX_DIMS];
    int rank[MAX_INPUTS];
} Inputs;

typedef struct Kernel {
    const struct FastdpOp *op;
    char node[128]; /* the node's name, for error messages */
    /* the dims of the inputs that are constants (the weights; rank -1 for the others), as
       checked at session creation: a constant's shape cannot change, so each call reads only
       its data pointer (4 C API calls and an allocation fewer per weight) */
    Inputs constants;
} Kernel;

/* an op: the OrtCustomOp onnxruntime sees, then what its callbacks look up */
typedef struct FastdpOp {
    OrtCustomOp base; /* first: onnxruntime's op pointer is the FastdpOp's */
    const char *name;
    size_t n_inputs;
    const char *const *input_names;
    const int *input_ranks;
    int (*check)(const int64_t dims[][MAX_DIMS], const int *rank, char *why, size_t size);
} FastdpOp;


static OrtStatus *fail(int code, const char *op, const char *node, const char *why) {
    char message[512];
    snprintf(message, sizeof message, "fastdp op %s (node '%s'): %s", op, node, why);
    return ((CreateStatusFn)ort[API_CREATE_STATUS])(code, message);
}

static OrtStatus *tensor_dims(const void *value, int64_t *dims, int *rank) {
    void *info = NULL;
    size_t count = 0;
    OrtStatus *status = ((TypeAndShapeFn)ort[API_GET_TENSOR_TYPE_AND_SHAPE])(value, &info);
    if (status) return status;
    status = ((DimsCountFn)ort[API_GET_DIMENSIONS_COUNT])(info, &count);
    if (!status && count <= MAX_DIMS) status = ((DimsFn)ort[API_GET_DIMENSIONS])(info, dims, count);
    ((ReleaseFn)ort[API_RELEASE_TENSOR_TYPE_AND_SHAPE_INFO])(info);
    *rank = count <= MAX_DIMS ? (int)count : MAX_DIMS + 1; /* too many: refused by the check */
    return status;
}

/* ranks and sizes: every input's rank as declared, every size within [0, MAX_SIZE] */
#define ANY_RANK (-1) /* an input_ranks entry: any rank from 0 to MAX_DIMS */

static int check_ranks(const FastdpOp *op, const Inputs *in, char *why, size_t size) {
    for (size_t i = 0; i < op->n_inputs; ++i) {
        if (in->rank[i] < 0) continue;
        if (op->input_ranks[i] == ANY_RANK && in->rank[i] > MAX_DIMS) {
            snprintf(why, size, "input %zu (%s) must have rank %d at most, got more", i,
                     op->input_names[i], MAX_DIMS);
            return 0;
        }
        if (op->input_ranks[i] != ANY_RANK && in->rank[i] != op->input_ranks[i]) {
            snprintf(why, size, "input %zu (%s) must have rank %d, got rank %d", i,
                     op->input_names[i], op->input_ranks[i], in->rank[i]);
            return 0;
        }
        for (int j = 0; j < in->rank[i]; ++j)
            if (in->dims[i][j] < -1 || in->dims[i][j] > MAX_SIZE) {
                snprintf(why, size, "input %zu (%s) has size %lld on axis %d", i,
                         op->input_names[i], (long long)in->dims[i][j], j);
                return 0;
            }
    }
    return 1;
}

/* one size that several inputs share: all known ones (>= 0) equal and at least `least` */
typedef struct Agreed {
    int64_t value;
    const char *from;
} Agreed;

static int agree(Agreed *a, int64_t value, int64_t least, const char *what, const char *input,
                 char *why, size_t size) {
    if (value < 0) return 1; /* unknown at kernel creation */
    if (value < least) {
        snprintf(why, size, "%s of input %s is %lld, must be at least %lld", what, input,
                 (long long)value, (long long)least);
        return 0;
    }
    if (a->value >= 0 && a->value != value) {
        snprintf(why, size, "%s of input %s is %lld but %lld in input %s", what, input,
                 (long long)value, (long long)a->value, a->from);
        return 0;
    }
    a->value = value, a->from = input;
    return 1;
}

#define DIM(i, j) (rank[i] < 0 ? -1 : dims[i][j])

static const char *const mamba_names[] = {"xz", "conv_w", "conv_b", "x_proj",
                                          "dt_proj_t", "dt_bias", "A2", "D"};
static const int mamba_ranks[] = {3, 2, 1, 2, 2, 1, 2, 1};

static int mamba_check(const int64_t dims[][MAX_DIMS], const int *rank, char *why, size_t size) {
    Agreed D = {-1, ""}, R = {-1, ""}, N = {-1, ""}, P = {-1, ""}, K = {-1, ""};
    const int64_t xz_last = DIM(0, 2);
    if (xz_last >= 0 && xz_last % 2) {
        snprintf(why, size, "the last axis of input xz (u | z) must be even, got %lld",
                 (long long)xz_last);
        return 0;
    }
    int ok = agree(&D, xz_last < 0 ? -1 : xz_last / 2, 1, "D (half the last axis)", "xz", why, size);
    static const int d_inputs[][2] = {{1, 1}, {2, 0}, {3, 1}, {4, 1}, {5, 0}, {6, 1}, {7, 0}};
    for (int i = 0; ok && i < 7; ++i) {
        const int input = d_inputs[i][0], axis = d_inputs[i][1];
        ok = agree(&D, DIM(input, axis), 1, "D (channels)", mamba_names[input], why, size);
    }
    ok = ok && agree(&K, DIM(1, 0), 1, "the kernel size", "conv_w", why, size);
    ok = ok && agree(&R, DIM(4, 0), 1, "the dt rank", "dt_proj_t", why, size);
    ok = ok && agree(&N, DIM(6, 0), 1, "the state size", "A2", why, size);
    ok = ok && agree(&P, DIM(3, 0), 3, "R + 2N (rows)", "x_proj", why, size);
    if (ok && P.value >= 0 && R.value >= 0 && N.value >= 0 && P.value != R.value + 2 * N.value) {
        snprintf(why, size, "input x_proj has %lld rows, expected dt rank %lld + 2 x state %lld",
                 (long long)P.value, (long long)R.value, (long long)N.value);
        ok = 0;
    }
    return ok;
}

static const char *const norm_names[] = {"x", "bias", "gamma", "beta", "eps"};
static const int norm_ranks[] = {2, 1, 1, 1, 1};
static const int norm_max_ranks[] = {3, 1, 1, 1, 1};

static int norm_check(const int64_t dims[][MAX_DIMS], const int *rank, char *why, size_t size) {
    Agreed C = {-1, ""}, one = {-1, ""};
    int ok = rank[0] < 0 || agree(&C, dims[0][rank[0] - 1], 1, "C (channels)", "x", why, size);
    for (int i = 1; ok && i < 4; ++i) ok = agree(&C, DIM(i, 0), 1, "C", norm_names[i], why, size);
    if (ok && rank[0] == 3) ok = agree(&one, dims[0][1], 1, "the number of points", "x", why, size);
    if (ok && DIM(4, 0) >= 0 && DIM(4, 0) != 1) {
        snprintf(why, size, "input eps must hold 1 value, got %lld", (long long)DIM(4, 0));
        ok = 0;
    }
    return ok;
}

/* FiLMMambaLayer: the layer's input, its FiLM, its LayerNorm, then MambaInner's weights between
   in_proj and out_proj (the op computes both projections too) */
static const char *const layer_names[] = {
    "x", "scale", "shift", "norm_w", "norm_b", "eps", "in_proj_p", "conv_w", "conv_b",
    "x_proj_p", "dt_proj_t", "dt_bias", "A2", "D", "out_proj_p"};
static const int layer_ranks[] = {3, 3, 3, 1, 1, 1, 3, 2, 1, 3, 2, 1, 2, 1, 3};

enum { S_BATCH, S_LENGTH, S_ONE, S_HIDDEN, S_INNER, S_IN_PANELS, S_X_PANELS, S_OUT_PANELS,
       S_PANEL, S_KERNEL, S_STATE, S_RANK, S_COUNT };
static const char *const layer_sizes[] = {
    "the batch size", "the sequence length", "the FiLM token axis (1)", "H (the model width)",
    "D (channels)", "the number of panels", "the number of panels", "the number of panels",
    "the panel width", "the kernel size", "the state size", "the dt rank"};
/* (input, axis, size) for every axis of every input; `least` of each size */
static const int layer_axes[][3] = {
    {0, 0, S_BATCH}, {0, 1, S_LENGTH}, {0, 2, S_HIDDEN}, {1, 0, S_BATCH}, {1, 1, S_ONE},
    {1, 2, S_HIDDEN}, {2, 0, S_BATCH}, {2, 1, S_ONE}, {2, 2, S_HIDDEN}, {3, 0, S_HIDDEN},
    {4, 0, S_HIDDEN}, {6, 0, S_IN_PANELS}, {6, 1, S_HIDDEN}, {6, 2, S_PANEL}, {7, 0, S_KERNEL},
    {7, 1, S_INNER}, {8, 0, S_INNER}, {9, 0, S_X_PANELS}, {9, 1, S_INNER}, {9, 2, S_PANEL},
    {10, 0, S_RANK}, {10, 1, S_INNER}, {11, 0, S_INNER}, {12, 0, S_STATE}, {12, 1, S_INNER},
    {13, 0, S_INNER}, {14, 0, S_OUT_PANELS}, {14, 1, S_INNER}, {14, 2, S_PANEL}};
static const int64_t layer_least[S_COUNT] = {0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1};

/* a projection's panels (ceil(outputs / PANEL), inputs, PANEL): 1 when `panels` is that count */
static int panels_fit(int64_t panels, int64_t outputs, const char *input, char *why, size_t size) {
    const int64_t expected = (outputs + PANEL - 1) / PANEL;
    if (panels < 0 || outputs < 0 || panels == expected) return 1;
    snprintf(why, size, "input %s has %lld panels, expected ceil(%lld / %d) = %lld", input,
             (long long)panels, (long long)outputs, PANEL, (long long)expected);
    return 0;
}

static int layer_check(const int64_t dims[][MAX_DIMS], const int *rank, char *why, size_t size) {
    Agreed s[S_COUNT];
    for (int i = 0; i < S_COUNT; ++i) s[i] = (Agreed){-1, ""};
    int ok = 1;
    for (size_t a = 0; ok && a < sizeof layer_axes / sizeof layer_axes[0]; ++a) {
        const int input = layer_axes[a][0], axis = layer_axes[a][1], which = layer_axes[a][2];
        ok = agree(&s[which], DIM(input, axis), layer_least[which], layer_sizes[which],
                   layer_names[input], why, size);
    }
    if (ok && s[S_ONE].value > 1) {
        snprintf(why, size, "inputs scale and shift must have shape (B, 1, H), got %lld tokens",
                 (long long)s[S_ONE].value);
        ok = 0;
    }
    if (ok && s[S_PANEL].value >= 0 && s[S_PANEL].value != PANEL) {
        snprintf(why, size, "the projections' panels must be %d columns wide, got %lld",
                 PANEL, (long long)s[S_PANEL].value);
        ok = 0;
    }
    const int64_t D = s[S_INNER].value;
    ok = ok && panels_fit(s[S_IN_PANELS].value, D < 0 ? -1 : 2 * D, "in_proj_p", why, size);
    ok = ok && panels_fit(s[S_OUT_PANELS].value, s[S_HIDDEN].value, "out_proj_p", why, size);
    const int64_t R = s[S_RANK].value, N = s[S_STATE].value;
    ok = ok && panels_fit(s[S_X_PANELS].value, R < 0 || N < 0 ? -1 : R + 2 * N, "x_proj_p", why,
                          size);
    if (ok && DIM(5, 0) >= 0 && DIM(5, 0) != 1) {
        snprintf(why, size, "input eps must hold 1 value, got %lld", (long long)DIM(5, 0));
        ok = 0;
    }
    return ok;
}

/* HeadConv: FastDP's head conv1d over the tokens, "same" padding (K odd) */
static const char *const head_conv_names[] = {"x", "weight_p", "bias"};
static const int head_conv_ranks[] = {3, 3, 1};

/* The head conv's (K H, H_c) window weight as column panels (HeadConv's weight_p, DenoiserHead's
   conv_p): panels of at most PANEL columns, as many as H_c needs, K H rows with K odd. */
static int conv_window_fits(const Agreed *width, const Agreed *panels, const Agreed *outputs,
                            const Agreed *rows, const Agreed *H, const char *input, char *why,
                            size_t size) {
    if (width->value > PANEL) {
        snprintf(why, size, "input %s must be panels of %d columns, got %lld", input, PANEL,
                 (long long)width->value);
        return 0;
    }
    if (!panels_fit(panels->value, outputs->value, input, why, size)) return 0;
    if (rows->value >= 0 && H->value >= 0 &&
        (rows->value % H->value || (rows->value / H->value) % 2 == 0)) {
        snprintf(why, size, "input %s has %lld rows: not an odd kernel size times H = %lld", input,
                 (long long)rows->value, (long long)H->value);
        return 0;
    }
    return 1;
}

static int head_conv_check(const int64_t dims[][MAX_DIMS], const int *rank, char *why,
                           size_t size) {
    Agreed H = {-1, ""}, out = {-1, ""}, panels = {-1, ""}, width = {-1, ""}, rows = {-1, ""};
    int ok = agree(&H, DIM(0, 2), 1, "H (input channels)", "x", why, size);
    ok = ok && agree(&panels, DIM(1, 0), 1, "the number of panels", "weight_p", why, size);
    ok = ok && agree(&rows, DIM(1, 1), 1, "K H (window rows)", "weight_p", why, size);
    ok = ok && agree(&width, DIM(1, 2), PANEL, "the panel width", "weight_p", why, size);
    ok = ok && agree(&out, DIM(2, 0), 1, "the output channels", "bias", why, size);
    return ok && conv_window_fits(&width, &panels, &out, &rows, &H, "weight_p", why, size);
}

/* Mish: any shape, elementwise */
static const char *const mish_names[] = {"x"};
static const int mish_ranks[] = {ANY_RANK};

static int mish_check(const int64_t dims[][MAX_DIMS], const int *rank, char *why, size_t size) {
    (void)dims, (void)rank, (void)why, (void)size;
    return 1;
}

/* DenoiserHead: FastDPBackbone.head_out (norm_f, head conv, mish, the linear head) */
static const char *const head_names[] = {"x", "norm_w", "norm_b", "eps",
                                         "conv_p", "conv_b", "head_w", "head_b"};
static const int head_ranks[] = {3, 1, 1, 1, 3, 1, 2, 1};

static int head_check(const int64_t dims[][MAX_DIMS], const int *rank, char *why, size_t size) {
    Agreed H = {-1, ""}, Hc = {-1, ""}, A = {-1, ""}, width = {-1, ""};
    Agreed conv_panels = {-1, ""}, rows = {-1, ""};
    int ok = agree(&H, DIM(0, 2), 1, "H (the model width)", "x", why, size);
    ok = ok && agree(&H, DIM(1, 0), 1, "H (the model width)", "norm_w", why, size);
    ok = ok && agree(&H, DIM(2, 0), 1, "H (the model width)", "norm_b", why, size);
    ok = ok && agree(&conv_panels, DIM(4, 0), 1, "the number of panels", "conv_p", why, size);
    ok = ok && agree(&rows, DIM(4, 1), 1, "K H (window rows)", "conv_p", why, size);
    ok = ok && agree(&width, DIM(4, 2), PANEL, "the panel width", "conv_p", why, size);
    ok = ok && agree(&Hc, DIM(5, 0), 1, "the conv's output channels", "conv_b", why, size);
    ok = ok && agree(&Hc, DIM(6, 0), 1, "the conv's output channels", "head_w", why, size);
    ok = ok && agree(&A, DIM(6, 1), 1, "the action size", "head_w", why, size);
    ok = ok && agree(&A, DIM(7, 0), 1, "the action size", "head_b", why, size);
    ok = ok && conv_window_fits(&width, &conv_panels, &Hc, &rows, &H, "conv_p", why, size);
    if (ok && DIM(3, 0) >= 0 && DIM(3, 0) != 1) {
        snprintf(why, size, "input eps must hold 1 value, got %lld", (long long)DIM(3, 0));
        ok = 0;
    }
    return ok;
}

/* DDIMStep: one DDIMScheduler.step; coefficients (6) as kernels.h's ddim_step reads them */
static const char *const ddim_names[] = {"model_output", "sample", "coefficients"};
static const int ddim_ranks[] = {3, 3, 1};

static int ddim_check(const int64_t dims[][MAX_DIMS], const int *rank, char *why, size_t size) {
    static const char *const axes[] = {"the batch size", "the horizon", "the action size"};
    int ok = 1;
    for (int j = 0; ok && j < 3; ++j) {
        Agreed n = {-1, ""};
        ok = agree(&n, DIM(0, j), 0, axes[j], "model_output", why, size) &&
             agree(&n, DIM(1, j), 0, axes[j], "sample", why, size);
    }
    if (ok && DIM(2, 0) >= 0 && DIM(2, 0) != 6) {
        snprintf(why, size, "input coefficients must hold 6 values, got %lld",
                 (long long)DIM(2, 0));
        ok = 0;
    }
    return ok;
}

/* the rank and size checks of `op` on `in`; NULL when they pass */
static OrtStatus *check_inputs(const Kernel *kernel, const Inputs *in) {
    char why[320];
    if (check_ranks(kernel->op, in, why, sizeof why) &&
        kernel->op->check((const int64_t(*)[MAX_DIMS])in->dims, in->rank, why, sizeof why))
        return NULL;
    return fail(ORT_INVALID_ARGUMENT, kernel->op->name, kernel->node, why);
}

static OrtStatus *read_inputs(const Kernel *kernel, void *context, Inputs *in) {
    const FastdpOp *op = kernel->op;
    size_t count = 0;
    OrtStatus *status = ((ContextCountFn)ort[API_KERNEL_CONTEXT_GET_INPUT_COUNT])(context, &count);
    if (status) return status;
    if (count != op->n_inputs) return fail(ORT_INVALID_ARGUMENT, op->name, kernel->node, "wrong number of inputs");
    for (size_t i = 0; i < count; ++i) {
        const void *value = NULL;
        void *ptr = NULL;
        status = ((GetInputFn)ort[API_KERNEL_CONTEXT_GET_INPUT])(context, i, &value);
        if (!status && !value) return fail(ORT_INVALID_ARGUMENT, op->name, kernel->node, "an input is missing");
        if (!status && kernel->constants.rank[i] >= 0) {
            memcpy(in->dims[i], kernel->constants.dims[i], sizeof in->dims[i]);
            in->rank[i] = kernel->constants.rank[i];
        } else if (!status) {
            status = tensor_dims(value, in->dims[i], &in->rank[i]);
        }
        if (!status) status = ((MutableDataFn)ort[API_GET_TENSOR_MUTABLE_DATA])((void *)value, &ptr);
        if (status) return status;
        in->data[i] = (const float *)ptr;
    }
    return check_inputs(kernel, in);
}

static OrtStatus *output(const Kernel *kernel, void *context, const int64_t *dims, size_t rank,
                         float **y) {
    void *value = NULL, *ptr = NULL;
    OrtStatus *status = ((GetOutputFn)ort[API_KERNEL_CONTEXT_GET_OUTPUT])(context, 0, dims, rank, &value);
    if (!status && value) status = ((MutableDataFn)ort[API_GET_TENSOR_MUTABLE_DATA])(value, &ptr);
    int64_t elements = 1;
    for (size_t i = 0; i < rank; ++i) elements *= dims[i];
    if (!status && !ptr && elements > 0)
        status = fail(ORT_FAIL, kernel->op->name, kernel->node, "no output buffer");
    *y = (float *)ptr;
    return status;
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

static OrtStatus *check_eps(const Kernel *kernel, float eps) {
    if (eps >= 0.0f && eps < 1.0f) return NULL; /* false for NaN too */
    return fail(ORT_INVALID_ARGUMENT, kernel->op->name, kernel->node, "eps must be in [0, 1)");
}

/* the decays' exp2 (exp2_decay_f) needs delta A2 <= 0: A2 = -exp(A_log)^T log2(e) is */
static OrtStatus *check_A2(const Kernel *kernel, int64_t count, const float *A2) {
    if (all_nonpositive(count, A2)) return NULL;
    return fail(ORT_INVALID_ARGUMENT, kernel->op->name, kernel->node,
                "input A2 (-exp(A_log) log2(e)) must be <= 0 everywhere, without NaN");
}

static OrtStatus *mamba_inner_compute(void *kernel_ptr, void *context) {
    const Kernel *kernel = (const Kernel *)kernel_ptr;
    Inputs in;
    OrtStatus *status = read_inputs(kernel, context, &in);
    if (!status) status = check_A2(kernel, in.dims[6][0] * in.dims[6][1], in.data[6]);
    if (status) return status;
    const int64_t *xz = in.dims[0], *conv = in.dims[1], *proj = in.dims[3], *A = in.dims[6];
    Shape s = {xz[0], xz[1], xz[2] / 2, conv[0], A[0], proj[0] - 2 * A[0], proj[0]};
    int64_t out_dims[3] = {s.batch, s.length, s.dim};
    float *y = NULL;
    if ((status = output(kernel, context, out_dims, 3, &y))) return status;
    if (s.batch * s.length == 0) return NULL;
    float *work = (float *)malloc(scratch_floats(&s) * sizeof(float)); /* per call: thread-safe */
    if (!work) return fail(ORT_FAIL, kernel->op->name, kernel->node, "out of memory");
    FLUSHED(mamba_inner(&s, in.data[0], in.data[1], in.data[2], in.data[3], X_PROJ_ROWS,
                        in.data[4], in.data[5], in.data[6], in.data[7], y, work));
    free(work);
    return NULL;
}


/* FiLMMambaLayer: x (B, L, H), scale, shift (B, 1, H), norm_w, norm_b (H), eps (1),
   in_proj_p (ceil(2D / 24), H, 24), MambaInner's weights but x_proj_p (ceil((R + 2N) / 24), D,
   24), out_proj_p (ceil(H / 24), D, 24) -> (B, L, H); the projections as column panels
   (kernels.h, matmul_panels) */
static OrtStatus *film_mamba_layer_compute(void *kernel_ptr, void *context) {
    const Kernel *kernel = (const Kernel *)kernel_ptr;
    Inputs in;
    OrtStatus *status = read_inputs(kernel, context, &in);
    if (!status) status = check_eps(kernel, in.data[5][0]);
    if (!status) status = check_A2(kernel, in.dims[12][0] * in.dims[12][1], in.data[12]);
    if (status) return status;
    const int64_t *x = in.dims[0], R = in.dims[10][0], N = in.dims[12][0];
    const Shape s = {x[0], x[1], in.dims[8][0], in.dims[7][0], N, R, R + 2 * N};
    float *y = NULL;
    if ((status = output(kernel, context, x, 3, &y))) return status;
    if (s.batch * s.length == 0) return NULL;
    const LayerWeights w = {in.data[3], in.data[4], in.data[6], in.data[7], in.data[8],
                            in.data[9], in.data[10], in.data[11], in.data[12], in.data[13],
                            in.data[14], in.data[5][0]};
    float *work = (float *)malloc(layer_scratch_floats(&s, x[2]) * sizeof(float)); /* per call */
    if (!work) return fail(ORT_FAIL, kernel->op->name, kernel->node, "out of memory");
    FLUSHED(film_mamba_layer(&s, x[2], in.data[0], in.data[1], in.data[2], &w, y, work));
    free(work);
    return NULL;
}

/* HeadConv: x (B, L, H), weight_p (ceil(H_out / 24), K H, 24), bias (H_out) -> (B, L, H_out) */
static OrtStatus *head_conv_compute(void *kernel_ptr, void *context) {
    const Kernel *kernel = (const Kernel *)kernel_ptr;
    Inputs in;
    OrtStatus *status = read_inputs(kernel, context, &in);
    if (status) return status;
    const int64_t B = in.dims[0][0], L = in.dims[0][1], H = in.dims[0][2];
    const int64_t out_dims[3] = {B, L, in.dims[2][0]};
    float *y = NULL;
    if ((status = output(kernel, context, out_dims, 3, &y))) return status;
    if (B * L == 0) return NULL;
    const int64_t K = in.dims[1][1] / H;
    float *windows = (float *)malloc((size_t)(L * K * H) * sizeof(float)); /* per call */
    if (!windows) return fail(ORT_FAIL, kernel->op->name, kernel->node, "out of memory");
    head_conv(B, L, H, K, out_dims[2], in.data[0], in.data[1], in.data[2], y, windows);
    free(windows);
    return NULL;
}

/* Mish: x (any shape) -> x tanh(softplus(x)) */
static OrtStatus *mish_compute(void *kernel_ptr, void *context) {
    const Kernel *kernel = (const Kernel *)kernel_ptr;
    Inputs in;
    OrtStatus *status = read_inputs(kernel, context, &in);
    if (status) return status;
    int64_t count = 1;
    for (int i = 0; i < in.rank[0]; ++i) count *= in.dims[0][i];
    float *y = NULL;
    if ((status = output(kernel, context, in.dims[0], (size_t)in.rank[0], &y))) return status;
    FLUSHED(for (int64_t i = 0; i < count; ++i) y[i] = mish_f(in.data[0][i]));
    return NULL;
}

/* PointNormRelu: x (M, C), bias, gamma, beta (C), eps (1) -> relu(LayerNorm(x + bias)) (M, C) */
static OrtStatus *point_norm_relu_compute(void *kernel_ptr, void *context) {
    const Kernel *kernel = (const Kernel *)kernel_ptr;
    Inputs in;
    OrtStatus *status = read_inputs(kernel, context, &in);
    if (!status) status = check_eps(kernel, in.data[4][0]);
    if (status) return status;
    const int64_t rows = in.dims[0][0], C = in.dims[0][1];
    float *y = NULL;
    if ((status = output(kernel, context, in.dims[0], 2, &y))) return status;
    const float eps = in.data[4][0];
    for (int64_t r = 0; r < rows; ++r) {
        float *out = y + r * C;
        bias_layer_norm(C, in.data[0] + r * C, in.data[1], in.data[2], in.data[3], eps, out);
        for (int64_t c = 0; c < C; ++c) out[c] = out[c] > 0.0f ? out[c] : 0.0f;
    }
    return NULL;
}

/* PointNormMaxRelu: x (F, P, C), bias, gamma, beta (C), eps (1)
   -> relu(max over the P points of LayerNorm(x + bias)) (F, C): DP3's last layer and pooling */
static OrtStatus *point_norm_max_relu_compute(void *kernel_ptr, void *context) {
    const Kernel *kernel = (const Kernel *)kernel_ptr;
    Inputs in;
    OrtStatus *status = read_inputs(kernel, context, &in);
    if (!status) status = check_eps(kernel, in.data[4][0]);
    if (status) return status;
    const int64_t frames = in.dims[0][0], points = in.dims[0][1], C = in.dims[0][2];
    const int64_t out_dims[2] = {frames, C};
    float *y = NULL;
    if ((status = output(kernel, context, out_dims, 2, &y))) return status;
    if (frames == 0) return NULL;
    float *row = (float *)malloc((size_t)C * sizeof(float)); /* per call: thread-safe */
    if (!row) return fail(ORT_FAIL, kernel->op->name, kernel->node, "out of memory");
    const float eps = in.data[4][0];
    for (int64_t f = 0; f < frames; ++f) {
        float *out = y + f * C;
        for (int64_t p = 0; p < points; ++p) {
            bias_layer_norm(C, in.data[0] + (f * points + p) * C, in.data[1], in.data[2],
                            in.data[3], eps, p == 0 ? out : row);
            if (p > 0) /* NaN wins the max, so that a NaN point is not hidden */
                for (int64_t c = 0; c < C; ++c) out[c] = (row[c] > out[c] || row[c] != row[c]) ? row[c] : out[c];
        }
        for (int64_t c = 0; c < C; ++c) out[c] = out[c] > 0.0f || out[c] != out[c] ? out[c] : 0.0f;
    }
    free(row);
    return NULL;
}

/* DenoiserHead: x (B, L, H), norm_w, norm_b (H), eps (1), conv_p (ceil(H_c / 24), K H, 24),
   conv_b (H_c), head_w (H_c, A), head_b (A) -> (B, L, A) */
static OrtStatus *denoiser_head_compute(void *kernel_ptr, void *context) {
    const Kernel *kernel = (const Kernel *)kernel_ptr;
    Inputs in;
    OrtStatus *status = read_inputs(kernel, context, &in);
    if (!status) status = check_eps(kernel, in.data[3][0]);
    if (status) return status;
    const int64_t B = in.dims[0][0], L = in.dims[0][1], H = in.dims[0][2];
    const HeadWeights w = {in.data[1], in.data[2], in.data[4], in.data[5], in.data[6],
                           in.data[7], in.data[3][0], in.dims[4][1] / H, in.dims[5][0],
                           in.dims[7][0]};
    const int64_t out_dims[3] = {B, L, w.actions};
    float *y = NULL;
    if ((status = output(kernel, context, out_dims, 3, &y))) return status;
    if (B * L == 0) return NULL;
    float *work = (float *)malloc(head_scratch_floats(L, H, &w) * sizeof(float)); /* per call */
    if (!work) return fail(ORT_FAIL, kernel->op->name, kernel->node, "out of memory");
    FLUSHED(denoiser_head(B, L, H, in.data[0], &w, y, work));
    free(work);
    return NULL;
}

/* DDIMStep: model_output, sample (B, T, A), coefficients (6) -> the sample at the previous
   timestep (B, T, A); coefficients a_t, b_t > 0, a_prev, b_prev >= 0 finite, clip > 0 (inf:
   none), prediction 0 or 1, else refused */
static OrtStatus *ddim_step_compute(void *kernel_ptr, void *context) {
    const Kernel *kernel = (const Kernel *)kernel_ptr;
    Inputs in;
    OrtStatus *status = read_inputs(kernel, context, &in);
    if (status) return status;
    const float *c = in.data[2];
    int sound = c[0] > 0.0f && c[1] > 0.0f && c[2] >= 0.0f && c[3] >= 0.0f && c[4] > 0.0f &&
                (c[5] == 0.0f || c[5] == 1.0f); /* false for NaN */
    for (int i = 0; i < 4; ++i) sound = sound && c[i] - c[i] == 0.0f; /* finite */
    if (!sound)
        return fail(ORT_INVALID_ARGUMENT, kernel->op->name, kernel->node,
                    "input coefficients must be a_t, b_t > 0, a_prev, b_prev >= 0 (finite), "
                    "clip > 0 and prediction 0 or 1");
    float *y = NULL;
    if ((status = output(kernel, context, in.dims[0], 3, &y))) return status;
    const int64_t n = in.dims[0][0] * in.dims[0][1] * in.dims[0][2];
    ddim_step(n, in.data[0], in.data[1], c, y);
    return NULL;
}

/* at session creation: the node's name, and the checks on the inputs that are constants (the
   weights), so that a malformed file is refused when it is loaded */
static OrtStatus *create_kernel(const OrtCustomOp *base, const void *api, const void *info,
                                void **out) {
    (void)api;
    const FastdpOp *op = (const FastdpOp *)base;
    Kernel *kernel = (Kernel *)calloc(1, sizeof(Kernel));
    if (!kernel) return fail(ORT_FAIL, op->name, "?", "out of memory");
    kernel->op = op;
    size_t length = 0;
    OrtStatus *status = ((NodeNameFn)ort[API_KERNEL_INFO_GET_NODE_NAME])(info, NULL, &length);
    if (!status && length <= sizeof kernel->node)
        status = ((NodeNameFn)ort[API_KERNEL_INFO_GET_NODE_NAME])(info, kernel->node, &length);
    else if (!status)
        snprintf(kernel->node, sizeof kernel->node, "(a long name)");
    size_t count = 0;
    if (!status) status = ((InfoCountFn)ort[API_KERNEL_INFO_GET_INPUT_COUNT])(info, &count);
    if (!status && count != op->n_inputs) {
        char why[96];
        snprintf(why, sizeof why, "%zu inputs, expected %zu", count, op->n_inputs);
        status = fail(ORT_INVALID_ARGUMENT, op->name, kernel->node, why);
    }
    Inputs *in = &kernel->constants;
    for (size_t i = 0; i < MAX_INPUTS; ++i) in->rank[i] = -1;
    for (size_t i = 0; !status && i < count; ++i) {
        int constant = 0;
        const void *value = NULL;
        status = ((ConstantInputFn)ort[API_KERNEL_INFO_GET_CONSTANT_INPUT])(info, i, &constant, &value);
        if (!status && constant && value) status = tensor_dims(value, in->dims[i], &in->rank[i]);
    }
    if (!status) status = check_inputs(kernel, in);
    if (status) {
        free(kernel);
        return status;
    }
    *out = kernel;
    return NULL;
}

static void kernel_destroy(void *kernel_ptr) { free(kernel_ptr); }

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

/* version ORT_API with every field: V1 CreateKernel / KernelCompute NULL, the V2 ones (status) */
#define FASTDP_OP(op_name_, inputs_, compute_, names_, ranks_, check_)                             \
    {{ORT_API, NULL, op_name, op_provider, float_type, n_inputs, float_type, n_outputs, NULL,      \
      kernel_destroy, zero, zero, zero, one, one, one, one, create_kernel, compute_, NULL, one,    \
      last_version, no_pairs, release_pairs, no_pairs, release_pairs},                             \
     op_name_, inputs_, names_, ranks_, check_}

static const FastdpOp ops[] = {
    FASTDP_OP("MambaInner", 8, mamba_inner_compute, mamba_names, mamba_ranks, mamba_check),
    FASTDP_OP("PointNormRelu", 5, point_norm_relu_compute, norm_names, norm_ranks, norm_check),
    FASTDP_OP("PointNormMaxRelu", 5, point_norm_max_relu_compute, norm_names, norm_max_ranks,
              norm_check),
    FASTDP_OP("FiLMMambaLayer", 15, film_mamba_layer_compute, layer_names, layer_ranks,
              layer_check),
    FASTDP_OP("HeadConv", 3, head_conv_compute, head_conv_names, head_conv_ranks, head_conv_check),
    FASTDP_OP("Mish", 1, mish_compute, mish_names, mish_ranks, mish_check),
    FASTDP_OP("DenoiserHead", 8, denoiser_head_compute, head_names, head_ranks, head_check),
    FASTDP_OP("DDIMStep", 3, ddim_step_compute, ddim_names, ddim_ranks, ddim_check),
};

/* the entry point onnxruntime calls from SessionOptions.register_custom_ops_library */
__attribute__((visibility("default"))) OrtStatus *RegisterCustomOps(void *options,
                                                                     const OrtApiBase *base) {
    OrtApiTable api = base->GetApi(ORT_API);
    if (!api) { /* an older runtime: version 1 is always there, to say so */
        char message[256];
        snprintf(message, sizeof message,
                 "fastdp's custom ops need onnxruntime 1.%d or newer (C API version %d); this "
                 "is onnxruntime %s", ORT_API, ORT_API, base->GetVersionString());
        OrtApiTable v1 = base->GetApi(1);
        return v1 ? ((CreateStatusFn)v1[API_CREATE_STATUS])(ORT_FAIL, message) : NULL;
    }
    ort = api; /* the same table for every registration */
    void *domain = NULL;
    OrtStatus *status = ((CreateDomainFn)ort[API_CREATE_CUSTOM_OP_DOMAIN])("ai.fastdp", &domain);
    for (size_t i = 0; !status && i < sizeof ops / sizeof ops[0]; ++i)
        status = ((DomainAddFn)ort[API_CUSTOM_OP_DOMAIN_ADD])(domain, &ops[i].base);
    if (!status) status = ((AddDomainFn)ort[API_ADD_CUSTOM_OP_DOMAIN])(options, domain);
    return status;
}

/* ---- the selective scan for training (called from fastdp/policy/scan.py through ctypes) -------
 *
 * Batch rows [b0, b1) of the recurrence alone, float32, contiguous, token-major:
 *   u, delta (B, L, D); A2 (N, D) = A^T log2(e) (A = -exp(A_log), as MambaInner's); Bm, Cm (B, L, N)
 *   h_t = 2^(delta_t A2) h_{t-1} + Bm_t delta_t u_t (h_{-1} = 0), y_t = Cm_t h_t  -> y (B, L, D)
 * The backward recomputes the states per batch row (h and the decays: 2 L N D floats of scratch,
 * in cache) and runs the adjoint G_t = Cm_t gy_t + a_{t+1} G_{t+1} back in time, writing the
 * gradients of u, delta, Bm, Cm, and adding A^T's (natural base) into gAT (one per calling
 * thread: the caller sums them). What PyTorch's autograd does in ~12 passes over (B, L, N, D) tensors, in one.
 * Returns 0, or -1 when the scratch memory cannot be allocated. */

static void scan_states(int64_t L, int64_t D, int64_t N, const float *u, const float *delta,
                        const float *A2, const float *Bm, float *restrict hs, float *restrict as,
                        float *restrict du) {
    for (int64_t t = 0; t < L; ++t) {
        const float *ut = u + t * D, *dt = delta + t * D;
        for (int64_t d = 0; d < D; ++d) du[d] = dt[d] * ut[d];
        for (int64_t n = 0; n < N; ++n) {
            const float bn = Bm[t * N + n];
            const float *restrict an = A2 + n * D;
            const float *restrict prev = t ? hs + ((t - 1) * N + n) * D : NULL;
            float *restrict h = hs + (t * N + n) * D, *restrict a = as + (t * N + n) * D;
            for (int64_t d = 0; d < D; ++d) {
                a[d] = exp2_neg_f(dt[d] * an[d]);
                h[d] = (prev ? a[d] * prev[d] : 0.0f) + bn * du[d];
            }
        }
    }
}

static void scan_forward_rows(int64_t b0, int64_t b1, int64_t L, int64_t D, int64_t N,
                              const float *u, const float *delta, const float *A2, const float *Bm,
                              const float *Cm, float *y, float *h, float *du) {
    for (int64_t b = b0; b < b1; ++b) {
        const float *ub = u + b * L * D, *db = delta + b * L * D;
        const float *bb = Bm + b * L * N, *cb = Cm + b * L * N;
        memset(h, 0, (size_t)(N * D) * sizeof(float));
        for (int64_t t = 0; t < L; ++t) {
            const float *ut = ub + t * D, *dt = db + t * D;
            float *restrict yt = y + (b * L + t) * D;
            for (int64_t d = 0; d < D; ++d) {
                du[d] = dt[d] * ut[d];
                yt[d] = 0.0f;
            }
            scan_block(D, D, N, dt, du, A2, bb + t * N, cb + t * N, h, yt, 0);
        }
    }
}

__attribute__((visibility("default"))) int fastdp_scan_forward(
    int64_t b0, int64_t b1, int64_t L, int64_t D, int64_t N, const float *u, const float *delta,
    const float *A2, const float *Bm, const float *Cm, float *y) {
    float *h = (float *)malloc((size_t)(N * D + D) * sizeof(float));
    if (!h) return -1;
    FLUSHED(scan_forward_rows(b0, b1, L, D, N, u, delta, A2, Bm, Cm, y, h, h + N * D));
    free(h);
    return 0;
}

/* the adjoint of one token t of batch row b (states hs and decays as of the row recomputed); one
   pass over the channels per state. `zeros` (D floats) stands in for the decays after the last
   token and the states before the first, so that the loop has no branch. */
static void scan_backward_token(int64_t t, int64_t L, int64_t D, int64_t N, const float *ut,
                                const float *dt, const float *gyt, const float *A2,
                                const float *bt, const float *ct, const float *hs,
                                const float *as, float *restrict G, float *restrict work,
                                float *gut, float *gdt, float *gAT, float *gBt, float *gCt) {
    const float ln2 = 0.693147181f;
    float *restrict du = work, *restrict gdu = work + D, *restrict gdd = work + 2 * D;
    const float *restrict zeros = work + 3 * D;
    for (int64_t d = 0; d < D; ++d) {
        du[d] = dt[d] * ut[d];
        gdu[d] = 0.0f;
        gdd[d] = 0.0f;
    }
    for (int64_t n = 0; n < N; ++n) {
        const float bn = bt[n], cn = ct[n];
        const float *restrict an = A2 + n * D;
        const float *restrict h = hs + (t * N + n) * D;
        const float *restrict a = as + (t * N + n) * D;
        const float *restrict next = t + 1 < L ? as + ((t + 1) * N + n) * D : zeros;
        const float *restrict prev = t > 0 ? hs + ((t - 1) * N + n) * D : zeros;
        float *restrict g = G + n * D, *restrict gA = gAT + n * D;
        float sum_c = 0.0f, sum_b = 0.0f;
#pragma omp simd reduction(+ : sum_c, sum_b)
        for (int64_t d = 0; d < D; ++d) {
            const float gh = next[d] * g[d] + cn * gyt[d]; /* dL/dh_t */
            g[d] = gh;
            sum_c += h[d] * gyt[d];
            sum_b += gh * du[d];
            gdu[d] += gh * bn;
            const float p = gh * prev[d] * a[d]; /* dL/d(delta_t A) */
            gdd[d] += p * an[d] * ln2;
            gA[d] += p * dt[d];
        }
        gCt[n] = sum_c;
        gBt[n] = sum_b;
    }
    for (int64_t d = 0; d < D; ++d) {
        gut[d] = gdu[d] * dt[d];
        gdt[d] = gdu[d] * ut[d] + gdd[d];
    }
}

static void scan_backward_rows(int64_t b0, int64_t b1, int64_t L, int64_t D, int64_t N,
                               const float *u, const float *delta, const float *A2,
                               const float *Bm, const float *Cm, const float *gy, float *gu,
                               float *gdelta, float *gAT, float *gB, float *gC, float *work) {
    float *hs = work, *as = work + L * N * D, *G = as + L * N * D, *rest = G + N * D;
    for (int64_t b = b0; b < b1; ++b) {
        const float *ub = u + b * L * D, *db = delta + b * L * D;
        scan_states(L, D, N, ub, db, A2, Bm + b * L * N, hs, as, rest);
        memset(G, 0, (size_t)(N * D) * sizeof(float));
        for (int64_t t = L - 1; t >= 0; --t) {
            const int64_t td = (b * L + t) * D, tn = (b * L + t) * N;
            scan_backward_token(t, L, D, N, u + td, delta + td, gy + td, A2, Bm + tn, Cm + tn,
                                hs, as, G, rest, gu + td, gdelta + td, gAT, gB + tn, gC + tn);
        }
    }
}

__attribute__((visibility("default"))) int fastdp_scan_backward(
    int64_t b0, int64_t b1, int64_t L, int64_t D, int64_t N, const float *u, const float *delta,
    const float *A2, const float *Bm, const float *Cm, const float *gy, float *gu, float *gdelta,
    float *gAT, float *gB, float *gC) {
    float *work = (float *)calloc((size_t)(2 * L * N * D + N * D + 4 * D), sizeof(float));
    if (!work) return -1; /* calloc: the last D floats are the zeros of scan_backward_token */
    FLUSHED(scan_backward_rows(b0, b1, L, D, N, u, delta, A2, Bm, Cm, gy, gu, gdelta, gAT, gB, gC,
                               work));
    free(work);
    return 0;
}
