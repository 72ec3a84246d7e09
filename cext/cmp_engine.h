/*
 * cmp_engine.h - the detector, written once: every per-motor decision of companion in C99.
 *
 * One engine decides for the live service, replay, the demo, calibration and the evaluations.
 * It takes inputs in order (ESC readings, set-points, ticks; cmp_input) and gives, per reading,
 * the motor's state and what it was decided from (cmp_assessment, the channels' statistics),
 * and the events entered (cmp_event). The rules are those of the streaming Pipeline as it stood
 * when the engine replaced it: companion/detect/oracle.py keeps that readable Python version as
 * the oracle the tests hold the engine to, decision for decision, and its docstrings say why each
 * rule is what it is. In order, per reading:
 *   the clock (a backward step beyond clock_step_s re-anchors the time base: time_step),
 *   the pairing with the motor's newest set-point at or before it (a few older ones are kept),
 *   the telemetry timeouts of every motor (telemetry_lost),
 *   the source check (conflicting_sources: sensor_invalid; node_changed),
 *   the reading-rate check after CMP_ENG_RATE_READINGS intervals (rate_too_low, rate_mismatch),
 *   validity (ranges, NaN, the error counter's jump), command lost (no or a stale set-point),
 *   the envelope, the one-step and free-running predictions (two cmp_streams),
 *   clear / hold / active (spool-up grace), the load (torque, back-EMF) and thermal errors,
 *   the channels' windows, common mode (median of the fresh others), bias, threshold, the
 *   signed sides, confirmation, the stall rule, the fault latch, the common-cause quorum,
 *   the state, envelope asymmetry, not_monitoring and its reason, and the events entered.
 *
 * Everything is caller-owned and allocated once (cmp_engine_bytes, cmp_engine_init): the step
 * never allocates, never calls into Python and may run without the GIL. Not thread-safe: one
 * engine, one caller at a time.
 *
 * The numbering of states and reasons is companion/kinds.py's STATES and REASONS (the binding
 * exports these names and a test holds them equal).
 */
#ifndef CMP_ENGINE_H
#define CMP_ENGINE_H

#include <stddef.h>
#include <stdint.h>

#include "cmp_rnn.h"

#ifdef __cplusplus
extern "C" {
#endif

#define CMP_ENG_MAX_CHAN 32
#define CMP_ENG_MAX_MOTORS 64 /* the common-cause event names its motors in a 64-bit mask */
#define CMP_ENG_MAX_FILT 1000
#define CMP_ENG_MAX_TORQUE_SMOOTHING 10
#define CMP_ENG_RATE_READINGS 50 /* a motor's reading period is checked after this many */
#define CMP_ENG_SP_HISTORY 16    /* set-points kept besides the newest (a reading overtaken) */
#define CMP_ENG_MIN_OTHERS 2     /* common mode needs this many other motors' values */

/* states: kinds.STATES */
enum {
    CMP_ST_STARTING = 0,
    CMP_ST_OK,
    CMP_ST_WARNING,
    CMP_ST_FAULT,
    CMP_ST_TELEMETRY_LOST,
    CMP_ST_SENSOR_INVALID,
    CMP_ST_OUT_OF_ENVELOPE,
    CMP_ST_COMMAND_LOST,
    CMP_ST_NOT_MONITORING,
    CMP_ST_COUNT
};
/* reasons: kinds.REASONS */
enum {
    CMP_RS_NONE = 0,
    CMP_RS_NO_SETPOINTS,
    CMP_RS_INVALID_READINGS,
    CMP_RS_OUT_OF_ENVELOPE,
    CMP_RS_RATE_TOO_LOW,
    CMP_RS_TOO_FEW_MOTORS,
    CMP_RS_STARTING,
    CMP_RS_CONFLICTING_SOURCES,
    CMP_RS_COUNT
};
/* event kinds: a state entered (its CMP_ST_ code), or one of these */
enum {
    CMP_EV_TIME_STEP = 16,
    CMP_EV_RATE_TOO_LOW,
    CMP_EV_RATE_MISMATCH,
    CMP_EV_NODE_CHANGED,
    CMP_EV_ENVELOPE_ASYMMETRY,
    CMP_EV_COMMON_CAUSE
};
/* an event's signal: a channel's index, or one of these */
#define CMP_SIG_NONE (-1)
#define CMP_SIG_STALL (-2)

/* channel sources and signals: companion/detect/config.py (SOURCE_CODE, SIGNAL_INDEX) */
enum { CMP_SRC_ONE_STEP = 0, CMP_SRC_FREE_RUN, CMP_SRC_LOAD, CMP_SRC_THERMAL };

/* input kinds */
enum {
    CMP_IN_READING = 0,      /* an ESC reading: paired here with the motor's newest set-point */
    CMP_IN_SAMPLE,           /* a reading already paired (throttle and age given) */
    CMP_IN_SETPOINT,         /* a set-point on the ESCs' clock: judges the timeouts */
    CMP_IN_SETPOINT_ELSEWHERE, /* a set-point on another clock: no timeouts at its time */
    CMP_IN_TICK              /* the timeouts at t */
};
/* input flags */
#define CMP_INF_ERROR_COUNT 1u /* error_count is given */
#define CMP_INF_CONFLICT 2u    /* more than one source claims the ESC index */
#define CMP_INF_NODE_CHANGED 4u /* the first reading of a node accepted in place of another */
#define CMP_INF_BAD_COUNT 8u    /* an error counter beyond int64: no counter, an invalid reading */

typedef struct {
    double t;           /* s, the input's own stamp */
    double throttle;    /* set-point (CMP_IN_SETPOINT*, CMP_IN_SAMPLE) */
    double age;         /* s, the paired set-point's age (CMP_IN_SAMPLE) */
    double rpm, voltage, current, temperature;
    int64_t error_count;
    int32_t kind;
    int32_t motor;
    uint32_t flags;
    int32_t node;       /* the reporting node (for node_changed) */
} cmp_input;

typedef struct {
    double t;            /* the input's own stamp */
    double throttle;     /* the set-point paired (NaN without one) */
    double age;          /* its age (inf without one) */
    double predicted[CMP_N_OUT], free_run[CMP_N_OUT];
    double errors[3];    /* E_rpm, E_P, E_T of the one-step prediction (DESIGN.md floors) */
    int32_t motor, state, reason;
    int32_t n_events;    /* events this input entered (in the event buffer, in order) */
    uint32_t flags;      /* CMP_AF_*: what the reading was to the rules */
} cmp_assessment;
/* assessment flags */
#define CMP_AF_VALID 1u      /* finite, in range, no error jump, one source */
#define CMP_AF_LOST 2u       /* command lost (no or a stale set-point) */
#define CMP_AF_ENVELOPE 4u   /* inside the model's envelope */
#define CMP_AF_ACTIVE 8u     /* entered the windows (past the spool-up grace) */
#define CMP_AF_HOLD 16u      /* left the windows as they were */
#define CMP_AF_SPINNING 32u  /* a motor to be watched (rules.spinning) */
#define CMP_AF_GAP 64u       /* further from the motor's previous reading than the gap limit */
#define CMP_AF_ABSTAINED 128u /* a common-mode channel had too few fresh motors */
#define CMP_AF_STALLED 256u  /* the stall rule held */

typedef struct {
    double t;            /* the input's own stamp */
    double value, threshold;
    uint64_t motors;     /* common_cause: the motors (bit i: motor i) */
    int32_t motor;       /* -1: the vehicle */
    int32_t kind;        /* CMP_ST_* entered, or CMP_EV_* */
    int32_t signal;      /* channel index, CMP_SIG_STALL or CMP_SIG_NONE */
    int32_t reason;      /* CMP_RS_* */
} cmp_event;

typedef struct {
    int32_t source, signal, n_filt, is_signed, common_mode;
    double bias, tau;
} cmp_channel;

typedef struct {
    int32_t n_motors, n_chan;
    cmp_channel chan[CMP_ENG_MAX_CHAN];
    double sample_period_s, max_gap_s;
    int32_t input_filter; /* the model's (its file's input_filter) */
    double idle_throttle, rpm_floor, power_floor_w;
    double setpoint_timeout_s, telemetry_timeout_s, not_monitoring_s, clock_step_s;
    double spool_up_s, common_cause_window_s, stall_rpm, stall_throttle, error_window_s;
    int32_t confirm_samples, error_jump, torque_smoothing, free_run_horizon;
    int32_t free_run_outputs; /* CMP_CL_* bits the free run feeds back */
    double range_lo[4], range_hi[4]; /* rpm, V, A, degC of a valid reading */
    int32_t n_env;                   /* envelope tests: throttle (col -1) and voltage (col 1) */
    int32_t env_col[2];
    double env_lo[2], env_hi[2];     /* padded by the margin */
    double envelope_throttle_hi;     /* the model's, unpadded (NaN: none) */
    /* the load signature (companion/detect/load.py LoadConstants) */
    double ld_ke, ld_resistance, ld_efficiency, ld_friction, ld_viscous, ld_inertia, ld_k_q,
        ld_floor_rad_s, ld_min_throttle, ld_period;
    /* the thermal model (companion/detect/thermal.py ThermalState's constants) */
    double th_loss_c, th_inv_rc, th_tau, th_reset, th_settle;
    int32_t error_history; /* error-counter entries kept per motor (bounds error_window_s) */
} cmp_engine_config;

typedef struct cmp_engine cmp_engine;

/* Bytes an engine of this model and config needs (0: the config is out of range). */
size_t cmp_engine_bytes(const cmp_model *m, const cmp_engine_config *cfg);
/* The engine in mem (64-byte aligned, cmp_engine_bytes long); the config is copied.
 * CMP_E_SHAPE: a count out of range; CMP_E_OPTION: a parameter out of range. */
cmp_status cmp_engine_init(cmp_engine **out, const cmp_model *m, const cmp_engine_config *cfg,
                           void *mem, size_t bytes);
const cmp_engine_config *cmp_engine_config_of(const cmp_engine *e);

/* Inputs in order. Each reading input fills the next assessment and n_chan statistics (NaN
 * where none); every input may add events. Stops early, before an input that might not fit in
 * the event buffer (each needs n_motors + 6 free), and says how many it took in *n_done.
 * CMP_E_MOTOR: an input's motor is outside 0..n_motors-1 (*n_done: its index; nothing of it is
 * taken); CMP_E_OPTION: an unknown input kind. */
cmp_status cmp_engine_step(cmp_engine *e, const cmp_input *in, size_t n, cmp_assessment *out,
                           double *stats, cmp_event *events, size_t event_capacity,
                           size_t *n_events, size_t *n_done);
/* The same, and per reading the n_chan signed deviations the statistics are the magnitudes
 * of (raw - bias for a signed channel, common mode removed; the smoothed magnitude for an
 * absolute one; NaN where none): what calibration fits and the diagnosis reads. deviations
 * may be NULL. */
cmp_status cmp_engine_step_ex(cmp_engine *e, const cmp_input *in, size_t n,
                              cmp_assessment *out, double *stats, double *deviations,
                              cmp_event *events, size_t event_capacity, size_t *n_events,
                              size_t *n_done);

/* The stream starts again at t_in (the inputs' clock) after a spell the caller dropped (the live
 * intake's overload): every motor heard so far counts as heard at t_in for the telemetry
 * timeouts, and its next reading starts its windows again, as after a gap. */
void cmp_engine_resume(cmp_engine *e, double t_in);
/* What a motor's fault was confirmed from: the signal (a channel's index or CMP_SIG_STALL),
 * the side (+1 above, -1 below) and, per channel, the deviation the diagnosis reads (NaN where
 * undefined). 0 if the motor has no fault. */
int cmp_engine_fault_detail(const cmp_engine *e, int motor, int *signal, int *side,
                            double *deviations);
/* A motor's median reading period so far (s; NaN before two readings). */
double cmp_engine_reading_period(const cmp_engine *e, int motor);
int cmp_engine_state(const cmp_engine *e, int motor, int *reason);

typedef struct {
    uint64_t common_mode_abstained, time_steps, late_setpoints, error_history_full;
} cmp_engine_counters;
cmp_engine_counters cmp_engine_counters_of(const cmp_engine *e);

#ifdef __cplusplus
}
#endif
#endif /* CMP_ENGINE_H */
