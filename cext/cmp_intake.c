/* The live intake: see cmp_intake.h. */
#define _GNU_SOURCE
#include "cmp_intake.h"

#include <errno.h>
#include <math.h>
#include <poll.h>
#include <string.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#define READ_FRAMES 2048    /* frames per transport read */
/* socketcand bytes per recv: no message that makes a frame is shorter than CMP_SCD_MIN_MSG, so
 * a chunk this long never makes more frames than READ_FRAMES (cmp_scd_feed drops the excess) */
#define SCD_CHUNK ((READ_FRAMES - 1) * CMP_SCD_MIN_MSG)
#define POLL_MS 50          /* how long stopping may wait for the thread */
#define EV_PER_INPUT(cfg) ((size_t)(cfg)->n_motors + 6) /* cmp_engine_step's need per input */

struct cmp_intake {
    cmp_intake_config cfg;
    cmp_engine *engine;
    pthread_mutex_t *engine_lock;
    pthread_mutex_t lock; /* the ring, the decoder, the status */
    int wake_fd, wake_pending;
    cmp_telem *telem;
    int n_chan;
    /* the ring of decided inputs, and their events */
    cmp_intake_slot *slots;
    size_t head, count;       /* oldest slot, slots held */
    cmp_event *events;
    size_t ev_head, ev_count; /* oldest event, events held */
    cmp_event *scratch;       /* one input's events */
    /* the stamper */
    double offset, last;
    /* overload */
    double fresh_since;       /* first fresh frame since the last stale one (NaN: none yet) */
    double resume_until;      /* set-points judge no timeouts before this (monotonic) */
    cmp_intake_status st;
    /* the thread */
    pthread_t thread;
    int fd, transport, stop, started;
    cmp_scd_parser scd;
    cmp_can_frame frames[READ_FRAMES];
    char chunk[SCD_CHUNK];
};

static double now_of(clockid_t c) {
    struct timespec ts;
    clock_gettime(c, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static size_t align64(size_t n) { return (n + 63u) & ~(size_t)63u; }

size_t cmp_intake_bytes(const cmp_intake_config *cfg) {
    if (!cfg || cfg->capacity < 1 || cfg->event_capacity < 64) return 0;
    return align64(sizeof(cmp_intake)) + align64(cmp_telem_bytes()) +
           align64((size_t)cfg->capacity * sizeof(cmp_intake_slot)) +
           align64((size_t)cfg->event_capacity * sizeof(cmp_event)) +
           align64((CMP_ENG_MAX_MOTORS + 6) * sizeof(cmp_event) * 2);
}

cmp_status cmp_intake_init(cmp_intake **out, const cmp_intake_config *cfg, cmp_engine *engine,
                           pthread_mutex_t *engine_lock, int wake_fd, void *mem, size_t bytes) {
    const size_t need = cmp_intake_bytes(cfg);
    if (!out || !engine || !engine_lock || !mem) return CMP_E_OPTION;
    if (need == 0 || bytes < need || ((uintptr_t)mem & 63u)) return CMP_E_BUFFER;
    if (!(cfg->lag_limit_s > 0) || !(cfg->hold_s >= 0) || !(cfg->resume_s >= 0) ||
        !(cfg->step_s > 0) || cfg->source < CMP_SRC_AUTO || cfg->source > CMP_SRC_MAVLINK)
        return CMP_E_OPTION;
    memset(mem, 0, need);
    char *p = mem;
    cmp_intake *x = (cmp_intake *)p;
    p += align64(sizeof(cmp_intake));
    x->cfg = *cfg;
    cmp_status s = cmp_telem_init(&x->telem, &cfg->telem, p, cmp_telem_bytes());
    if (s != CMP_OK) return s;
    p += align64(cmp_telem_bytes());
    x->slots = (cmp_intake_slot *)p;
    p += align64((size_t)cfg->capacity * sizeof(cmp_intake_slot));
    x->events = (cmp_event *)p;
    p += align64((size_t)cfg->event_capacity * sizeof(cmp_event));
    x->scratch = (cmp_event *)p;
    x->engine = engine;
    x->engine_lock = engine_lock;
    x->n_chan = cmp_engine_config_of(engine)->n_chan;
    if (pthread_mutex_init(&x->lock, NULL) != 0) return CMP_E_OPTION;
    x->wake_fd = wake_fd;
    x->offset = NAN;
    x->last = -INFINITY;
    x->fresh_since = NAN;
    x->resume_until = -INFINITY;
    x->st.overload_since = x->st.overload_ended = x->st.source_chosen_t = NAN;
    x->st.overload_lag_s = NAN;
    x->st.t_newest = -INFINITY;
    x->st.source = cfg->source;
    x->fd = -1;
    cmp_scd_init(&x->scd);
    *out = x;
    return CMP_OK;
}

/* MonotonicStamper.__call__, with `now` the clock's reading */
static double stamp(cmp_intake *x, double source_t, double now) {
    const double step = x->cfg.step_s;
    double t = source_t + x->offset;
    if (!isfinite(source_t)) {
        t = now;
    } else if (!isfinite(t) || t > now) {
        if (isfinite(t) && t > now + step) x->st.clock_steps++;
        x->offset = now - source_t;
        t = now;
    }
    if (t < x->last) {
        if (t < x->last - step) { /* the source clock stepped back: re-anchor after it */
            x->st.clock_steps++;
            x->offset += x->last - t;
        } /* else a frame a little out of order: kept in order, the offset left alone */
        t = x->last;
    }
    x->last = t;
    return t;
}

static void wake(cmp_intake *x) {
    if (x->wake_fd < 0 || x->wake_pending) return;
    const uint64_t one = 1;
    if (write(x->wake_fd, &one, sizeof one) == (ssize_t)sizeof one) {
        x->wake_pending = 1;
        x->st.wakes++;
    }
}

/* drop the oldest slot and its events */
static void drop_oldest(cmp_intake *x) {
    const cmp_intake_slot *old = &x->slots[x->head];
    size_t ne = (size_t)old->n_events;
    if (ne > x->ev_count) ne = x->ev_count;
    x->ev_head = (x->ev_head + ne) % (size_t)x->cfg.event_capacity;
    x->ev_count -= ne;
    x->head = (x->head + 1) % (size_t)x->cfg.capacity;
    x->count--;
    x->st.ring_dropped++;
}

/* the overload state machine for one frame's inputs: 1 if they are to be decided. cycle: the
 * frame completes a RawCommand's set-points, or the set-points come from elsewhere: overload
 * ends only there, so that no motor's first fresh reading is paired with a set-point from
 * before the overload (command_lost) */
static int fresh(cmp_intake *x, double lag, double now, int cycle) {
    const cmp_intake_config *c = &x->cfg;
    if (lag > c->lag_limit_s) {
        if (!x->st.overloaded) {
            x->st.overloaded = 1;
            x->st.overloads++;
            x->st.overload_since = now;
            x->st.overload_lag_s = lag;
            wake(x);
        }
        x->fresh_since = NAN;
        return 0;
    }
    if (!x->st.overloaded) return 1;
    if (isnan(x->fresh_since)) x->fresh_since = now;
    /* at a RawCommand, or after twice the hold without one (the commands themselves stopped) */
    if (now - x->fresh_since < c->hold_s || (!cycle && now - x->fresh_since < 2 * c->hold_s))
        return 0;
    x->st.overloaded = 0;
    x->st.overload_ended = now;
    x->resume_until = now + c->resume_s;
    /* every motor's history starts again here: no silence judged from before the overload,
     * the windows restarted on fresh data (the engine lock is held: process()) */
    cmp_engine_resume(x->engine, now);
    wake(x);
    return 1;
}

/* one decoded input through the engine into the ring (both locks held) */
static void decide(cmp_intake *x, cmp_input *in, double source_t, int32_t power, double now) {
    cmp_intake_slot tmp;
    const int reading = in->kind == CMP_IN_READING;
    size_t n_ev = 0, done = 0;
    const size_t cap = (size_t)cmp_engine_config_of(x->engine)->n_motors + 6;
    const cmp_status s = cmp_engine_step(x->engine, in, 1, &tmp.a, tmp.stats, x->scratch, cap,
                                         &n_ev, &done);
    if (s != CMP_OK || done != 1) { /* a motor the engine lacks: a map beyond the model */
        x->st.rejected++;
        return;
    }
    x->st.decided++;
    while (x->count >= (size_t)x->cfg.capacity ||
           (n_ev && x->ev_count + n_ev > (size_t)x->cfg.event_capacity))
        drop_oldest(x);
    cmp_intake_slot *slot = &x->slots[(x->head + x->count) % (size_t)x->cfg.capacity];
    slot->in = *in;
    slot->source_t = source_t;
    slot->decided_wall = now_of(CLOCK_REALTIME);
    slot->decided_mono = now_of(CLOCK_MONOTONIC);
    slot->power_pct = power;
    slot->n_events = (int32_t)n_ev;
    if (reading) {
        slot->a = tmp.a;
        memcpy(slot->stats, tmp.stats, (size_t)x->n_chan * sizeof(double));
    }
    x->count++;
    for (size_t k = 0; k < n_ev; k++)
        x->events[(x->ev_head + x->ev_count + k) % (size_t)x->cfg.event_capacity] = x->scratch[k];
    x->ev_count += n_ev;
    if (n_ev) wake(x);
    (void)now;
}

static void process(cmp_intake *x, const cmp_can_frame *frames, size_t n, double now) {
    cmp_input ins[CMP_TELEM_MAX_OUT];
    double src[CMP_TELEM_MAX_OUT];
    int32_t pwr[CMP_TELEM_MAX_OUT];
    pthread_mutex_lock(&x->lock);
    pthread_mutex_lock(x->engine_lock);
    x->st.frames_read += n;
    for (size_t f = 0; f < n; f++) {
        const double t = stamp(x, frames[f].t, now);
        const double lag = now - t;
        if (t > x->st.t_newest) x->st.t_newest = t;
        const int k = cmp_telem_feed(x->telem, &frames[f], t, ins, src, pwr);
        if (k <= 0) continue;
        /* the lag of the frames that complete inputs: the telemetry's, not a stray frame's */
        x->st.lag_s = lag;
        if (lag > x->st.max_lag_s) x->st.max_lag_s = lag;
        const int cycle = ins[0].kind == CMP_IN_SETPOINT || x->st.source != CMP_SRC_RAW;
        const int take = fresh(x, lag, now, cycle);
        for (int j = 0; j < k; j++) {
            cmp_input *in = &ins[j];
            if (in->kind == CMP_IN_SETPOINT) {
                if (x->st.source == CMP_SRC_AUTO) {
                    x->st.source = CMP_SRC_RAW;
                    x->st.source_chosen_t = in->t;
                    wake(x);
                }
                if (x->st.source != CMP_SRC_RAW) {
                    x->st.ignored_setpoints++;
                    continue;
                }
                if (now < x->resume_until) in->kind = CMP_IN_SETPOINT_ELSEWHERE;
            }
            if (!take) {
                if (x->st.overloaded && !isnan(x->fresh_since))
                    x->st.hold_dropped++;
                else
                    x->st.stale_dropped++;
                continue;
            }
            decide(x, in, src[j], pwr[j], now);
        }
    }
    pthread_mutex_unlock(x->engine_lock);
    pthread_mutex_unlock(&x->lock);
}

void cmp_intake_feed(cmp_intake *x, const cmp_can_frame *frames, size_t n, double now) {
    if (x && frames && n) process(x, frames, n, now);
}

static void fail(cmp_intake *x, int err) {
    pthread_mutex_lock(&x->lock);
    x->st.error = err;
    wake(x);
    pthread_mutex_unlock(&x->lock);
}

static void *reader(void *arg) {
    cmp_intake *x = arg;
    (void)pthread_setname_np(pthread_self(), "can-intake"); /* top -H, /proc/PID/task: ours */
    struct pollfd pfd = {.fd = x->fd, .events = POLLIN};
    while (!__atomic_load_n(&x->stop, __ATOMIC_ACQUIRE)) {
        const int r = poll(&pfd, 1, POLL_MS);
        if (r < 0) {
            if (errno == EINTR) continue;
            fail(x, errno);
            break;
        }
        if (r == 0) continue;
        if (pfd.revents & (POLLERR | POLLNVAL)) {
            fail(x, pfd.revents & POLLNVAL ? EBADF : EIO);
            break;
        }
        const double now = now_of(CLOCK_MONOTONIC);
        if (x->transport == CMP_TR_SOCKETCAN) {
            int got;
            while ((got = cmp_socketcan_read(x->fd, x->frames, READ_FRAMES)) > 0) {
                x->st.reads++;
                process(x, x->frames, (size_t)got, now);
                if (got < READ_FRAMES) break;
            }
            if (got < 0) {
                fail(x, -got);
                break;
            }
        } else {
            const ssize_t got = recv(x->fd, x->chunk, sizeof x->chunk, MSG_DONTWAIT);
            if (got == 0) {
                fail(x, -1); /* the server closed the connection */
                break;
            }
            if (got < 0) {
                if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) continue;
                fail(x, errno);
                break;
            }
            x->st.reads++;
            /* as python-can's tcp_tune: acknowledge at once, or the relay's small writes wait
             * for the delayed ACK (40 ms) */
            const int one = 1;
            (void)setsockopt(x->fd, IPPROTO_TCP, TCP_QUICKACK, &one, sizeof one);
            const size_t n = cmp_scd_feed(&x->scd, x->chunk, (size_t)got, x->frames, READ_FRAMES);
            if (n > 0) process(x, x->frames, n, now);
        }
    }
    __atomic_store_n(&x->st.running, 0, __ATOMIC_RELEASE);
    return NULL;
}

int cmp_intake_start(cmp_intake *x, int fd, int transport) {
    if (!x || fd < 0 || (transport != CMP_TR_SOCKETCAN && transport != CMP_TR_SOCKETCAND))
        return EINVAL;
    if (x->started) return EBUSY;
    x->fd = fd;
    x->transport = transport;
    x->stop = 0;
    x->st.error = 0;
    x->st.running = 1;
    const int e = pthread_create(&x->thread, NULL, reader, x);
    if (e != 0) {
        x->st.running = 0;
        return e;
    }
    x->started = 1;
    return 0;
}

void cmp_intake_stop(cmp_intake *x) {
    if (!x || !x->started) return;
    __atomic_store_n(&x->stop, 1, __ATOMIC_RELEASE);
    pthread_join(x->thread, NULL);
    x->started = 0;
}

size_t cmp_intake_drain(cmp_intake *x, cmp_intake_slot *out, size_t max, cmp_event *events,
                        size_t event_max, size_t *n_events) {
    size_t n = 0, ne = 0;
    pthread_mutex_lock(&x->lock);
    while (n < max && x->count > 0) {
        const cmp_intake_slot *s = &x->slots[x->head];
        const size_t k = (size_t)s->n_events;
        if (ne + k > event_max) break;
        for (size_t j = 0; j < k; j++) {
            events[ne + j] = x->events[x->ev_head];
            x->ev_head = (x->ev_head + 1) % (size_t)x->cfg.event_capacity;
        }
        x->ev_count -= k;
        ne += k;
        out[n++] = *s;
        x->head = (x->head + 1) % (size_t)x->cfg.capacity;
        x->count--;
    }
    if (x->count == 0) x->wake_pending = 0;
    pthread_mutex_unlock(&x->lock);
    *n_events = ne;
    return n;
}

cmp_intake_status cmp_intake_status_of(cmp_intake *x) {
    pthread_mutex_lock(&x->lock);
    cmp_intake_status s = x->st;
    s.running = __atomic_load_n(&x->st.running, __ATOMIC_ACQUIRE);
    pthread_mutex_unlock(&x->lock);
    return s;
}

void cmp_intake_telem_counts(cmp_intake *x, cmp_telem_counts *out) {
    pthread_mutex_lock(&x->lock);
    *out = *cmp_telem_counts_of(x->telem);
    pthread_mutex_unlock(&x->lock);
}

void cmp_intake_set_source(cmp_intake *x, int source) {
    pthread_mutex_lock(&x->lock);
    if (source >= CMP_SRC_AUTO && source <= CMP_SRC_MAVLINK) x->st.source = source;
    pthread_mutex_unlock(&x->lock);
}
