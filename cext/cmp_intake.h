/* The live intake: CAN frames to the engine's decisions with no Python per frame (issue 29).
 *
 * One intake per CAN bus. Frames come from a transport read by the intake's own thread
 * (SocketCAN, socketcand: cmp_intake_start) or in bursts from the caller (the python-can buses:
 * cmp_intake_feed). Each frame is stamped on the monotonic clock (the stamper below), decoded
 * (cmp_telem, cmp_can.h) and each input it completes is decided by the engine right there
 * (cmp_engine_step); the input, its assessment, statistics and events go into a bounded ring
 * that the service drains at most 100 times a second (cmp_intake_drain) for everything that is
 * not a decision: the response stage, the recorder, the ground station.
 *
 * The engine is shared with the service's Python side (the telemetry timeouts of its tick, the
 * MAVLink set-points, the queries): every use of it holds engine_lock, which the caller gives.
 *
 * Overload is a state, not a backlog. A frame read more than lag_limit_s after it was received
 * (its kernel or relay stamp mapped onto the monotonic clock, against the clock when the intake
 * got to it) is stale: nothing it completes is decided, it is counted, and the intake is
 * overloaded. Overload ends once frames have been fresh for hold_s, at the next RawCommand (or
 * after twice hold_s without one), so that every motor's first fresh reading pairs with a fresh
 * set-point; everything decoded during the hold is dropped too, and the engine is told the
 * stream starts again (cmp_engine_resume: each motor's windows restart on fresh data, no
 * silence is judged from before the overload); for resume_s after that, set-points do not judge
 * the telemetry timeouts (CMP_IN_SETPOINT_ELSEWHERE), so a motor whose first fresh reading is a
 * few ms behind the first fresh set-point is not taken for a silent one. A full ring drops its
 * oldest slot (counted) rather than block the reader.
 *
 * Time: the stamper maps each frame's own stamp (wall clock) onto the monotonic clock as
 * companion/io/dronecan/can_bus.py MonotonicStamper does: the interface's spacing is kept,
 * re-anchored when the mapped time would run ahead of the clock (a forward step of the source
 * clock), or go back (a backward step); the result never decreases. */
#ifndef CMP_INTAKE_H
#define CMP_INTAKE_H

#include <pthread.h>
#include <stddef.h>
#include <stdint.h>

#include "cmp_can.h"
#include "cmp_engine.h"

enum { CMP_SRC_AUTO, CMP_SRC_RAW, CMP_SRC_MAVLINK };           /* the throttle source */
enum { CMP_TR_NONE, CMP_TR_SOCKETCAN, CMP_TR_SOCKETCAND };     /* the transport a thread reads */

typedef struct {
    cmp_telem_config telem;
    double lag_limit_s;  /* a frame older than this when read is stale: overload */
    double hold_s;       /* overload ends after frames have been fresh this long */
    double resume_s;     /* after overload, set-points judge no timeouts for this long */
    double step_s;       /* a re-anchoring of the stamper by more than this is a clock step */
    int32_t source;      /* CMP_SRC_*: the throttle source (AUTO: the first RawCommand picks RAW) */
    int32_t capacity;    /* ring slots (inputs) */
    int32_t event_capacity;
} cmp_intake_config;

typedef struct {
    cmp_input in;
    double source_t;     /* the frame's own stamp (wall clock) */
    double decided_wall; /* CLOCK_REALTIME after the engine decided (s) */
    double decided_mono; /* CLOCK_MONOTONIC, the same instant */
    int32_t power_pct;   /* esc.Status power_rating_pct; -1 for a set-point */
    int32_t n_events;    /* events this input entered (the next ones in the event ring) */
    cmp_assessment a;    /* readings only */
    double stats[CMP_ENG_MAX_CHAN];
} cmp_intake_slot;

typedef struct {
    uint64_t frames_read;        /* frames from the transport or the caller */
    uint64_t decided;            /* inputs through the engine */
    uint64_t stale_dropped;      /* inputs of stale frames, not decided */
    uint64_t hold_dropped;       /* inputs dropped while overload held */
    uint64_t ring_dropped;       /* decided inputs lost to a full ring (oldest first) */
    uint64_t ignored_setpoints;  /* RawCommand set-points of a source not chosen */
    uint64_t overloads;          /* overload episodes begun */
    uint64_t clock_steps;        /* stamper re-anchorings by more than step_s */
    uint64_t wakes;              /* times the wake fd was signalled */
    uint64_t reads;              /* transport reads that returned frames */
    uint64_t rejected;           /* inputs of a motor the engine does not have (the map's) */
    double max_lag_s;            /* the largest lag of a frame that completed inputs (s) */
    double lag_s;                /* the newest such frame's lag */
    double overload_lag_s;       /* the lag of the frame that began the current or last episode */
    double overload_since;       /* monotonic time of the current episode's start (NaN: none) */
    double overload_ended;       /* monotonic time the latest episode ended (NaN: none) */
    double t_newest;             /* the newest frame's mapped time, decided or not */
    double source_chosen_t;      /* when AUTO picked RAW (NaN: not by the intake) */
    int32_t overloaded;          /* 1 while overloaded */
    int32_t source;              /* CMP_SRC_* now */
    int32_t error;               /* the thread's end: 0 running or stopped, else errno (EOF: -1) */
    int32_t running;             /* 1 while the thread reads */
} cmp_intake_status;

typedef struct cmp_intake cmp_intake;

size_t cmp_intake_bytes(const cmp_intake_config *cfg);
/* The intake in mem (cmp_intake_bytes long, 64-byte aligned). engine and engine_lock are the
 * caller's and outlive the intake. wake_fd: written (8 bytes, an eventfd's count) when an
 * input entered events, at most once until the next drain; -1: none. */
cmp_status cmp_intake_init(cmp_intake **out, const cmp_intake_config *cfg, cmp_engine *engine,
                           pthread_mutex_t *engine_lock, int wake_fd, void *mem, size_t bytes);
/* Frames from the caller: stamped with `now` (monotonic s) as the clock reading of their
 * arrival; the wall clock for decided_wall is read here. */
void cmp_intake_feed(cmp_intake *x, const cmp_can_frame *frames, size_t n, double now);
/* A thread reading fd (CMP_TR_SOCKETCAN or CMP_TR_SOCKETCAND, non-blocking) until stopped or
 * the transport fails (status.error). 0, or an errno. */
int cmp_intake_start(cmp_intake *x, int fd, int transport);
/* Stop and join the thread (idempotent). The fd stays the caller's. */
void cmp_intake_stop(cmp_intake *x);
/* Move up to max slots and their events out, oldest first: the number of slots; *n_events the
 * events written (at most event_max; slots whose events do not fit stay for the next call). */
size_t cmp_intake_drain(cmp_intake *x, cmp_intake_slot *out, size_t max, cmp_event *events,
                        size_t event_max, size_t *n_events);
cmp_intake_status cmp_intake_status_of(cmp_intake *x);
/* The telemetry decoder's counts (a copy, taken under the intake's lock). */
void cmp_intake_telem_counts(cmp_intake *x, cmp_telem_counts *out);
/* The service chose the throttle source (CMP_SRC_RAW or CMP_SRC_MAVLINK). */
void cmp_intake_set_source(cmp_intake *x, int source);

#endif
