/*
 * cmp_rnn.h - prediction kernels of companion (C99 + GCC/Clang vector extensions).
 *
 * The maths is defined in shared/DESIGN.md ("Model file") and mirrored by
 * companion/model/reference.py. Everything here is caller-owned: the caller
 * asks how many floats a model or a stream needs, allocates them once (64-byte
 * aligned), and the hot path never allocates, locks or calls into Python.
 *
 * Units: cmp_predict takes windows in physical units (throttle, s, rpm, V, A,
 * degC) and returns physical units unless CMP_STANDARDIZED is passed, in which
 * case both sides are in the model's standardized units.
 */
#ifndef CMP_RNN_H
#define CMP_RNN_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define CMP_MAX_LAYERS 16
#define CMP_MAX_WIDTH 4096
#define CMP_MAX_HIST 64
#define CMP_N_IN 6   /* throttle, dt, rpm, voltage, current, temperature */
#define CMP_N_X 5    /* dt, rpm, voltage, current, temperature */
#define CMP_N_OUT 4  /* rpm, voltage, current, temperature */
#define CMP_BLOCK 16 /* floats per vector block: hidden widths are padded to it */
#define CMP_ALIGN_BYTES 64

typedef enum {
    CMP_OK = 0,
    CMP_E_NULL,        /* a required pointer was NULL */
    CMP_E_ARCH,        /* unknown architecture, or one this kernel does not run */
    CMP_E_SHAPE,       /* n_hist, layer count or a width out of range */
    CMP_E_ACTIVATION,  /* unknown activation */
    CMP_E_NONFINITE,   /* a weight or a standardization value is NaN or inf */
    CMP_E_STD,         /* a standardization std is <= 0 */
    CMP_E_BUFFER,      /* a caller buffer is too small or misaligned */
    CMP_E_MOTOR,       /* motor index out of range */
    CMP_E_ISA,         /* the requested instruction set is not available here */
    CMP_E_OPTION,      /* a stream option out of range (closed_loop mask, anchor_throttle) */
    CMP_STATUS_COUNT
} cmp_status;

/* Designated initializers keep the strings in step with the enum. */
const char *cmp_status_str(cmp_status s);

typedef enum { CMP_ARCH_RNN = 0, CMP_ARCH_LSTM = 1, CMP_ARCH_NN = 2 } cmp_arch;
typedef enum { CMP_ACT_LINEAR = 0, CMP_ACT_SELU = 1 } cmp_act;

typedef enum {
    CMP_ISA_AUTO = 0,     /* best available */
    CMP_ISA_BASELINE = 1, /* the compiler's default target (SSE2 on x86-64, NEON on aarch64) */
    CMP_ISA_AVX2 = 2,     /* x86-64-v3: AVX2 + FMA */
    CMP_ISA_AVX512 = 3    /* x86-64-v4: AVX-512 F/BW/DQ/VL */
} cmp_isa;
const char *cmp_isa_name(cmp_isa isa);
int cmp_isa_available(cmp_isa isa);

/* Flags for cmp_predict. */
#define CMP_STANDARDIZED 1u /* windows and outputs are in standardized units */

/*
 * A model as stored in the file (row-major, PyTorch's [out][in] layout):
 *   RNN:  W_in[i] (n_i x n_in_i), W_rec[i] (n_i x n_i), b[i] (n_i)
 *   LSTM: W_in[i] (4n_i x n_in_i), W_rec[i] (4n_i x n_i), b[i] (4n_i), gates i,f,g,o
 *   NN:   W_in[i] (n_i x n_in_i), W_rec[i] unused, b[i] (n_i);
 *         layer 0 takes 1 + 5 n_hist inputs (u[t], X[t-1], ..., X[t-n_hist])
 *   all:  out_W (4 x n_last), out_b (4); x_mean/x_std (6), y_mean/y_std (4).
 */
typedef struct {
    cmp_arch arch;
    int n_hist;
    int n_layers;
    int hidden[CMP_MAX_LAYERS];
    cmp_act activation;        /* hidden layers of RNN and NN */
    cmp_act output_activation; /* the output layer of all three */
    const float *W_in[CMP_MAX_LAYERS];
    const float *W_rec[CMP_MAX_LAYERS];
    const float *b[CMP_MAX_LAYERS];
    const float *out_W;
    const float *out_b;
    const float *x_mean, *x_std, *y_mean, *y_std;
} cmp_spec;

typedef struct cmp_model cmp_model;
typedef cmp_status (*cmp_forward_fn)(const cmp_model *m, const float *x_std, float *y_std,
                                     float *work);

/* A packed model: transposed, zero-padded weights in the caller's arena. */
struct cmp_model {
    cmp_spec spec;              /* scalar fields; the weight pointers point into the arena */
    int n_in[CMP_MAX_LAYERS];   /* input width of each layer */
    int n_pad[CMP_MAX_LAYERS];  /* hidden width padded to CMP_BLOCK */
    int max_pad;
    float *Wi[CMP_MAX_LAYERS];  /* n_in x (gates * n_pad): row k holds input k's weights */
    float *Wr[CMP_MAX_LAYERS];  /* n x (gates * n_pad) */
    float *bias[CMP_MAX_LAYERS];/* gates * n_pad */
    float *Wo;                  /* 4 x n_pad of the last layer */
    float bo[CMP_N_OUT];
    float x_mean[CMP_N_IN], x_std[CMP_N_IN], y_mean[CMP_N_OUT], y_std[CMP_N_OUT];
    /* the file-layout weights, kept for the thesis-faithful kernel */
    float *raw_W_in, *raw_W_rec, *raw_b, *raw_out_W;
    size_t work_floats;         /* scratch one prediction needs */
    cmp_isa isa;                /* the instruction set the forward pass was compiled for */
    cmp_forward_fn forward;
};

/* How many floats the arena for this spec must hold (0 and *err on a bad spec). */
size_t cmp_model_arena_floats(const cmp_spec *spec, cmp_status *err);
/* Validate spec, pack it into arena (64-byte aligned), pick the forward pass for isa. */
cmp_status cmp_model_init(cmp_model *m, const cmp_spec *spec, float *arena, size_t arena_floats,
                          cmp_isa isa);
/* Floats of scratch cmp_predict needs (64-byte aligned), whatever the batch. */
size_t cmp_work_floats(const cmp_model *m);

/*
 * Predict a batch of windows: windows (batch x n_hist x 6), out (batch x 4).
 * A window holding NaN or inf gives NaN outputs for that window only.
 */
cmp_status cmp_predict(const cmp_model *m, const float *windows, size_t batch, float *out,
                       float *work, unsigned flags);

/*
 * The thesis' Algorithm 2 (single-layer Elman RNN with SELU): plain loops over
 * the file-layout weights, the FIFO shift, and the output layer computed at
 * every step. Kept as the baseline the fast kernel is measured against.
 */
cmp_status cmp_predict_thesis(const cmp_model *m, const float *windows, size_t batch, float *out,
                              float *work, unsigned flags);

/* Multiply-adds one prediction performs (zero initial state skipped, output once). */
uint64_t cmp_macs_performed(const cmp_model *m);
/* The thesis' eq. 20: n_n n_h (n_i + n_o + n_n (2 n_l - 1)) for an n_l x n_n RNN. */
uint64_t cmp_macs_eq20(const cmp_model *m);

/*
 * Streaming: per-motor history kept in C. One call per ESC reading:
 * the window of X[t-n_hist..t-1] and u[..t] predicts Y[t]; only then does X[t]
 * enter the history. input_filter > 0 applies the thesis' moving average
 * (eq. 19, the mean of the last input_filter samples since the last restart)
 * to every model input. A NaN/inf reading, a non-increasing time or a gap
 * longer than max_gap_s restarts that motor's history.
 *
 * Closed loop (free run, "parallel model"): closed_loop is a bitmask over the
 * outputs (CMP_CL_RPM .. CMP_CL_TEMPERATURE). For a channel in the mask, when
 * this push predicted (the motor was ready and that output is finite) and the
 * filtered throttle at t is >= anchor_throttle, X[t] enters the history with
 * the prediction in place of the measurement (into the raw ring when
 * input_filter > 0, like a measurement). Otherwise, and always for dt, the
 * measurement enters: below the anchor throttle, at start and after every
 * restart the free run is re-anchored to the measurements. Mask 0 (the
 * default after cmp_stream_init) is the one-step predictor.
 */
#define CMP_CL_RPM 1u
#define CMP_CL_VOLTAGE 2u
#define CMP_CL_CURRENT 4u
#define CMP_CL_TEMPERATURE 8u
#define CMP_CL_ALL 15u
#define CMP_ANCHOR_THROTTLE_DEFAULT 0.1f
typedef struct {
    double t_prev;
    int have_prev;
    int n_u;      /* valid samples since restart */
    int n_x;      /* measurements with a dt since restart */
    int raw_pos_u, raw_pos_x;
} cmp_motor_state;

typedef struct {
    const cmp_model *m;
    int n_motors;
    int filter;     /* input_filter, 0 = none */
    double max_gap_s;
    cmp_motor_state *motor;
    float *u_hist;  /* n_motors x n_hist: filtered throttle, newest last */
    float *x_hist;  /* n_motors x n_hist x 5: filtered X, newest last */
    float *raw_u;   /* n_motors x F ring of raw throttle */
    float *raw_x;   /* n_motors x F x 5 ring of raw X */
    float *window;  /* n_hist x 6 */
    float *work;
    unsigned closed_loop;  /* CMP_CL_* bits, 0 = one-step */
    float anchor_throttle; /* free run only at filtered throttle >= this */
    int anchor_period;     /* re-anchor every this many samples, 0 = never */
} cmp_stream;

size_t cmp_stream_bytes(const cmp_model *m, int n_motors, int input_filter);
cmp_status cmp_stream_init(cmp_stream *s, const cmp_model *m, int n_motors, int input_filter,
                           double max_gap_s, void *mem, size_t bytes);
/* out: the physical prediction of (rpm, V, A, degC) at t, or four NaN when there is none. */
cmp_status cmp_stream_push(cmp_stream *s, int motor, double t, float throttle, float rpm,
                           float voltage, float current, float temperature, float out[CMP_N_OUT]);
cmp_status cmp_stream_reset(cmp_stream *s, int motor); /* motor < 0: all */
/* Set the free-run options (see above); CMP_E_OPTION for a mask outside 0..15 or a
 * non-finite anchor, and then nothing changes. Histories are kept: call
 * cmp_stream_reset(s, -1) to start every motor afresh. */
cmp_status cmp_stream_set_closed_loop(cmp_stream *s, unsigned closed_loop, float anchor_throttle);

/* Bound the free run's horizon: of every anchor_period measurements since a motor's
 * (re)start, the first n_hist enter the history as measured, so each free run starts
 * again from a window of measurements and no error can build up for longer than
 * anchor_period samples. 0 (the default) never re-anchors; otherwise it must exceed
 * n_hist (CMP_E_OPTION). */
cmp_status cmp_stream_set_anchor_period(cmp_stream *s, int anchor_period);
/*
 * n pushes in order, any interleaving of motors: motor (n), t (n), values (n x 5:
 * throttle, rpm, voltage, current, temperature), out (n x 4). Bit-identical to n calls of
 * cmp_stream_push. Every motor index is checked first: CMP_E_MOTOR pushes nothing.
 */
cmp_status cmp_stream_push_many(cmp_stream *s, size_t n, const int32_t *motor, const double *t,
                                const float *values, float *out);
/* 1 when the next push predicts, unless that reading restarts the history
 * (NaN/inf, a gap, a time that does not increase). */
int cmp_stream_ready(const cmp_stream *s, int motor);

#ifdef __cplusplus
}
#endif
#endif /* CMP_RNN_H */
