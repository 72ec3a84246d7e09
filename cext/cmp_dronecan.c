/* The DroneCAN decoder and the telemetry decoder in C: see cmp_can.h.
 *
 * Three layers, each the C twin of a Python module, check for check and count for count (the
 * tests hold them to it on the fuzz corpus, the golden vectors and scenario streams):
 *   - the transport (Decoder of companion/io/dronecan/decoder.py): frame checks, reassembly per
 *     (type, source node), toggle, transfer id (duplicate, stale), timeout and its sweep once
 *     per timeout period, oversize, the transfer CRC;
 *   - the payloads (companion/io/dronecan/messages.py): exact sizes, zero padding, float16;
 *   - the telemetry (TelemetryDecoder of can_bus.py and EscSources of esc_sources.py): the ESC
 *     index -> motor map, the flight controller's node, which node owns each ESC index.
 * Comparisons are written in the Python's own form (a > b, never !(a <= b)) so that NaN and
 * infinite stamps take the same branches in both. */
#include "cmp_can.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#define ESC_STATUS_ID 1034u
#define RAW_COMMAND_ID 1030u
#define NODE_STATUS_ID 341u
#define N_TYPES 3
#define N_NODES 128
/* Payload bytes kept of a transfer: the longest known payload (RawCommand, 20 x 14 bits) is
 * 35; a longer one is refused by its size, so only its length and CRC are needed. */
#define KEEP 40
#define TID_CLASH_COUNT 5 /* esc_sources.py TID_CLASH_COUNT */

const char *const CMP_DC_REASON_NAMES[CMP_DC_N_REASONS] = {
    [CMP_DC_ERROR_FRAME] = "error_frame",     [CMP_DC_REMOTE_FRAME] = "remote_frame",
    [CMP_DC_STANDARD_ID] = "standard_id",     [CMP_DC_FD_FRAME] = "fd_frame",
    [CMP_DC_BAD_DLC] = "bad_dlc",             [CMP_DC_BAD_ID] = "bad_id",
    [CMP_DC_SERVICE_FRAME] = "service_frame", [CMP_DC_ANONYMOUS] = "anonymous",
    [CMP_DC_UNKNOWN_TYPE] = "unknown_type",   [CMP_DC_WRONG_TOGGLE] = "wrong_toggle",
    [CMP_DC_SHORT_FRAME] = "short_frame",     [CMP_DC_DUPLICATE] = "duplicate",
    [CMP_DC_STALE] = "stale",                 [CMP_DC_INCOMPLETE] = "incomplete",
    [CMP_DC_MISSING_START] = "missing_start", [CMP_DC_OUT_OF_ORDER] = "out_of_order",
    [CMP_DC_ID_MISMATCH] = "id_mismatch",     [CMP_DC_OVERSIZE] = "oversize",
    [CMP_DC_TIMEOUT] = "timeout",             [CMP_DC_BAD_CRC] = "bad_crc",
    [CMP_DC_BAD_PAYLOAD] = "bad_payload",     [CMP_DC_NONFINITE] = "nonfinite",
};

/* The reassembly state of one (type, source node): decoder.py _Receiver. */
typedef struct {
    double t_start, last_t;
    int64_t len;    /* bytes of CRC + payload so far (len(buf) in Python) */
    uint32_t can_id;
    int32_t tid, last_tid;
    uint16_t crc;   /* the transfer CRC run over the payload bytes so far */
    uint8_t active, toggle;
    uint8_t buf[2 + KEEP]; /* the transfer CRC, then the first KEEP payload bytes */
} receiver;

/* esc_sources.py _Index: the owner and the nodes heard within the window. */
typedef struct {
    double heard_t[N_NODES];
    uint8_t heard[N_NODES];
    int32_t n_heard;
    int32_t owner; /* -1: none yet */
} esc_index;

/* esc_sources.py's deque of refusal times of one node (oldest first). */
typedef struct {
    double t[TID_CLASH_COUNT];
    int32_t n;
    uint8_t present; /* the node is in _clashes (the fast path needs it absent) */
} clash_times;

struct cmp_telem {
    cmp_telem_config cfg;
    cmp_telem_counts c;
    double next_sweep;
    uint16_t seed[N_TYPES]; /* the CRC register after each type's signature */
    receiver rx[N_TYPES][N_NODES];
    esc_index idx[CMP_TELEM_MAX_ESC];
    clash_times clash[N_NODES];
};

/* A transfer that passed every check (decoder.py Transfer; only what the layers above use). */
typedef struct {
    double t;
    int type; /* 0 esc.Status, 1 RawCommand, 2 NodeStatus */
    int node;
    int valid;
    /* esc.Status */
    uint32_t error_count;
    double voltage, current, temperature_k;
    int32_t rpm, power, esc;
    /* RawCommand */
    int n_cmd;
    int32_t cmd[20];
} transfer;

/* ---- CRC-16-CCITT-FALSE (crc.py) ---------------------------------------------------------- */

static uint16_t crc_table[256];
static int crc_ready;

static void crc_init_table(void) {
    for (unsigned b = 0; b < 256; b++) {
        unsigned crc = b << 8;
        for (int k = 0; k < 8; k++) crc = (crc & 0x8000u) ? ((crc << 1) ^ 0x1021u) : crc << 1;
        crc_table[b] = (uint16_t)(crc & 0xFFFFu);
    }
    crc_ready = 1;
}

static inline uint16_t crc_byte(uint16_t crc, uint8_t byte) {
    return (uint16_t)(((crc << 8) & 0xFFFFu) ^ crc_table[((crc >> 8) ^ byte) & 0xFFu]);
}

static uint16_t signature_crc(uint64_t signature) {
    uint16_t crc = 0xFFFFu;
    for (int k = 0; k < 8; k++) crc = crc_byte(crc, (uint8_t)(signature >> (8 * k)));
    return crc;
}

/* ---- payloads (messages.py) --------------------------------------------------------------- */

/* IEEE half to double, exactly (struct's 'e'). */
static double half(const uint8_t *p) {
    const unsigned h = (unsigned)p[0] | ((unsigned)p[1] << 8);
    const int e = (int)((h >> 10) & 0x1Fu), m = (int)(h & 0x3FFu);
    double v;
    if (e == 0) v = ldexp((double)m, -24);
    else if (e == 31) v = m ? NAN : INFINITY;
    else v = ldexp((double)(m + 1024), e - 25);
    return (h & 0x8000u) ? -v : v;
}

/* parse_esc_status: 0, or -1 (bad_payload) */
static int parse_esc_status(const uint8_t *p, int64_t size, transfer *tr) {
    if (size != 14 || (p[13] & 0x03u)) return -1;
    tr->error_count = (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
                      ((uint32_t)p[3] << 24);
    tr->voltage = half(p + 4);
    tr->current = half(p + 6);
    tr->temperature_k = half(p + 8);
    int32_t rpm = (int32_t)((uint32_t)p[10] | ((uint32_t)p[11] << 8) |
                            ((uint32_t)(p[12] >> 6) << 16));
    if (rpm & 0x20000) rpm -= 0x40000; /* int18: sign-extend from bit 17 */
    tr->rpm = rpm;
    tr->power = (int32_t)(((p[12] & 0x3Fu) << 1) | (p[13] >> 7));
    tr->esc = (int32_t)((p[13] >> 2) & 0x1Fu);
    return 0;
}

/* parse_raw_command: tail-array int14[<=20], zero padding, a size a sender produces. */
static int parse_raw_command(const uint8_t *p, int64_t size, transfer *tr) {
    const int64_t count = 8 * size / 14;
    if (count > 20 || (14 * count + 7) / 8 != size) return -1;
    const int pad = (int)(8 * size - 14 * count); /* 0..7 bits, the low bits of the last byte */
    if (size > 0 && (p[size - 1] & ((1u << pad) - 1u))) return -1;
    tr->n_cmd = (int)count;
    for (int i = 0; i < (int)count; i++) {
        const int pos = 14 * i, at = pos >> 3, off = pos & 7;
        uint32_t w = (uint32_t)p[at] << 16;
        if (at + 1 < size) w |= (uint32_t)p[at + 1] << 8;
        if (at + 2 < size) w |= p[at + 2];
        const uint32_t chunk = (w >> (24 - off - 14)) & 0x3FFFu;
        /* a 14-bit field: its low byte first in the stream, then its top 6 bits */
        const int32_t u = (int32_t)((chunk >> 6) | ((chunk & 0x3Fu) << 8));
        tr->cmd[i] = (u & 0x2000) ? u - 0x4000 : u;
    }
    return 0;
}

/* ---- the transport (decoder.py Decoder) --------------------------------------------------- */

static inline void reject(cmp_telem *d, int reason) { d->c.rejections[reason]++; }

/* Decoder.expire */
void cmp_telem_expire(cmp_telem *d, double t) {
    const double timeout = d->cfg.transfer_timeout_s;
    for (int k = 0; k < N_TYPES; k++)
        for (int n = 0; n < N_NODES; n++) {
            receiver *rx = &d->rx[k][n];
            if (rx->active && t - rx->t_start > timeout) {
                rx->active = 0;
                reject(d, CMP_DC_TIMEOUT);
            }
        }
    d->next_sweep = t + timeout;
}

/* Decoder._complete: parse, then the transfer; 1, or 0 if the payload does not parse. */
static int complete(cmp_telem *d, receiver *rx, int type, uint32_t can_id, int32_t tid,
                    double t, const uint8_t *payload, int64_t size, transfer *tr) {
    int bad;
    if (type == 0) bad = parse_esc_status(payload, size, tr);
    else if (type == 1) bad = parse_raw_command(payload, size, tr);
    else bad = size != 7 ? -1 : 0; /* parse_node_status: no field is used */
    if (bad) {
        reject(d, CMP_DC_BAD_PAYLOAD);
        return 0;
    }
    rx->last_tid = tid;
    rx->last_t = t;
    tr->t = t;
    tr->type = type;
    tr->node = (int)(can_id & 0x7Fu);
    tr->valid = 1;
    if (type == 0 && !(isfinite(tr->voltage) && isfinite(tr->current) &&
                       isfinite(tr->temperature_k))) {
        reject(d, CMP_DC_NONFINITE);
        tr->valid = 0;
        return 1;
    }
    d->c.accepted++;
    return 1;
}

/* Append data bytes to a transfer: kept up to KEEP payload bytes, all of them in the CRC. */
static void append(receiver *rx, const uint8_t *data, int n) {
    for (int k = 0; k < n; k++, rx->len++) {
        if (rx->len >= 2) rx->crc = crc_byte(rx->crc, data[k]);
        if (rx->len < 2 + KEEP) rx->buf[rx->len] = data[k];
    }
}

/* Decoder._transfer: the checks of one frame of a known type. 1: a transfer in *tr. */
static int transfer_frame(cmp_telem *d, const cmp_can_frame *f, double t, int type,
                          transfer *tr) {
    const double timeout = d->cfg.transfer_timeout_s;
    if (t >= d->next_sweep) cmp_telem_expire(d, t);
    const uint32_t can_id = f->can_id;
    receiver *rx = &d->rx[type][can_id & 0x7Fu];
    const int n = f->n;
    const uint8_t tail = f->data[n - 1];
    const int32_t tid = tail & 0x1F;
    if (rx->active && t - rx->t_start > timeout) {
        rx->active = 0;
        reject(d, CMP_DC_TIMEOUT);
    }
    if (tail & 0x80u) { /* start of transfer */
        /* checked before a transfer in progress is abandoned: a stray first frame must not
         * cost the current one */
        const int recent = t - rx->last_t < timeout;
        int reason = -1;
        if (tail & 0x20u) reason = CMP_DC_WRONG_TOGGLE;
        else if (n != 8 && !(tail & 0x40u)) reason = CMP_DC_SHORT_FRAME;
        else if ((rx->active && tid == rx->tid) || (recent && tid == rx->last_tid))
            reason = CMP_DC_DUPLICATE;
        else if (recent && ((tid - rx->last_tid) & 0x1F) >= 16) reason = CMP_DC_STALE;
        if (reason >= 0) {
            reject(d, reason);
            return 0;
        }
        if (rx->active) {
            rx->active = 0;
            reject(d, CMP_DC_INCOMPLETE);
        }
        if (tail & 0x40u) /* single frame: no CRC */
            return complete(d, rx, type, can_id, tid, t, f->data, n - 1, tr);
        rx->len = 0;
        rx->crc = d->seed[type];
        append(rx, f->data, n - 1);
        rx->active = 1;
        rx->can_id = can_id;
        rx->tid = tid;
        rx->toggle = 0x20;
        rx->t_start = t;
        return 0;
    }
    int reason = -1;
    if (!rx->active) reason = CMP_DC_MISSING_START;
    else if (tid != rx->tid) reason = CMP_DC_OUT_OF_ORDER;
    else if (can_id != rx->can_id) reason = CMP_DC_ID_MISMATCH;
    else if ((tail & 0x20u) != rx->toggle) reason = CMP_DC_WRONG_TOGGLE;
    else if (n != 8 && !(tail & 0x40u)) reason = CMP_DC_SHORT_FRAME;
    if (reason >= 0) {
        reject(d, reason);
        return 0;
    }
    if (rx->len + n - 1 > (int64_t)d->cfg.max_transfer_bytes + 2) {
        rx->active = 0;
        reject(d, CMP_DC_OVERSIZE);
        return 0;
    }
    append(rx, f->data, n - 1);
    if (!(tail & 0x40u)) {
        rx->toggle ^= 0x20u;
        return 0;
    }
    rx->active = 0;
    if (rx->crc != (uint16_t)(rx->buf[0] | (rx->buf[1] << 8))) {
        reject(d, CMP_DC_BAD_CRC);
        return 0;
    }
    const int64_t size = rx->len - 2;
    if (size <= 7) { /* a sender puts a payload that fits one frame in one frame */
        reject(d, CMP_DC_BAD_PAYLOAD);
        return 0;
    }
    return complete(d, rx, type, can_id, tid, rx->t_start, rx->buf + 2, size, tr);
}

/* Decoder.feed: the frame checks, then the transfer's. 1: a transfer in *tr. */
static int decode(cmp_telem *d, const cmp_can_frame *f, double t, transfer *tr) {
    const unsigned fl = f->flags;
    const uint32_t id = f->can_id;
    int reason;
    if (fl & CMP_CF_ERROR) reason = CMP_DC_ERROR_FRAME;
    else if (fl & CMP_CF_REMOTE) reason = CMP_DC_REMOTE_FRAME;
    else if (!(fl & CMP_CF_EXTENDED)) reason = CMP_DC_STANDARD_ID;
    else if (fl & CMP_CF_FD) reason = CMP_DC_FD_FRAME;
    else if (f->n == 0 || f->n > 8 || f->dlc != f->n) reason = CMP_DC_BAD_DLC;
    else if (id >= 0x20000000u) reason = CMP_DC_BAD_ID;
    else if (id & 0x80u) reason = CMP_DC_SERVICE_FRAME;
    else if (!(id & 0x7Fu)) reason = CMP_DC_ANONYMOUS;
    else {
        const uint32_t type_id = (id >> 8) & 0xFFFFu;
        const int type = type_id == ESC_STATUS_ID    ? 0
                         : type_id == RAW_COMMAND_ID ? 1
                         : type_id == NODE_STATUS_ID ? 2
                                                     : -1;
        if (type >= 0) return transfer_frame(d, f, t, type, tr);
        reason = CMP_DC_UNKNOWN_TYPE;
    }
    reject(d, reason);
    return 0;
}

/* ---- which node reports each ESC index (esc_sources.py EscSources) ------------------------ */

/* EscSources.clash */
static void sources_clash(cmp_telem *d, int node, double t) {
    clash_times *c = &d->clash[node];
    c->present = 1;
    if (c->n == TID_CLASH_COUNT) { /* the deque's popleft */
        memmove(c->t, c->t + 1, (TID_CLASH_COUNT - 1) * sizeof c->t[0]);
        c->n--;
    }
    c->t[c->n++] = t;
}

/* EscSources.check: 0 (its one node), CMP_INF_CONFLICT or CMP_INF_NODE_CHANGED. */
static uint32_t sources_check(cmp_telem *d, int index, int node, double t) {
    esc_index *s = &d->idx[index];
    clash_times *c = &d->clash[node];
    /* the usual case: the owner, alone, no clash (Python checks the count of nodes heard, not
     * which one: so does this) */
    if (s->owner == node && s->n_heard == 1 && !c->present) {
        if (!s->heard[node]) {
            s->heard[node] = 1;
            s->n_heard++;
        }
        s->heard_t[node] = t;
        return 0;
    }
    const double window = d->cfg.node_change_s;
    const int clash = c->present && c->n >= TID_CLASH_COUNT && t - c->t[0] < window;
    if (c->present && t - c->t[c->n - 1] >= window) {
        c->present = 0; /* long past: the fast path again */
        c->n = 0;
    }
    int others = 0;
    for (int k = 0; k < N_NODES; k++) {
        if (!s->heard[k]) continue;
        if (t - s->heard_t[k] >= window) { /* silent for the window: no longer a claimant */
            s->heard[k] = 0;
            s->n_heard--;
        } else if (k != node) {
            others++;
        }
    }
    if (!s->heard[node]) {
        s->heard[node] = 1;
        s->n_heard++;
    }
    s->heard_t[node] = t;
    const int32_t expected = d->cfg.expected_node[index];
    char *why = d->c.last_conflict;
    const size_t cap = sizeof d->c.last_conflict;
    if (expected >= 0 && node != expected) {
        snprintf(why, cap, "node %d reports ESC %d, expected node %d", node, index,
                 (int)expected);
    } else if (clash) {
        snprintf(why, cap, "two devices with node id %d report ESC %d", node, index);
    } else if (others) {
        size_t at = (size_t)snprintf(why, cap, "nodes ");
        int first = 1;
        for (int k = 0; k < N_NODES && at < cap; k++) {
            if (!s->heard[k]) continue; /* every claimant within the window, node included */
            at += (size_t)snprintf(why + at, cap - at, first ? "%d" : ", %d", k);
            first = 0;
        }
        if (at < cap) snprintf(why + at, cap - at, " report ESC %d", index);
    } else if (expected < 0 && s->owner >= 0 && s->owner != node) {
        snprintf(d->c.last_change, sizeof d->c.last_change, "ESC %d: node %d in place of node %d",
                 index, node, (int)s->owner);
        s->owner = node;
        d->c.node_changes++;
        return CMP_INF_NODE_CHANGED;
    } else {
        s->owner = node;
        return 0;
    }
    d->c.conflicting_readings++;
    return CMP_INF_CONFLICT;
}

/* ---- the telemetry decoder (can_bus.py TelemetryDecoder) ---------------------------------- */

size_t cmp_telem_bytes(void) { return sizeof(cmp_telem); }

cmp_status cmp_telem_init(cmp_telem **out, const cmp_telem_config *cfg, void *mem,
                          size_t bytes) {
    if (!out || !cfg || !mem) return CMP_E_NULL;
    if (bytes < sizeof(cmp_telem) || ((uintptr_t)mem & 7u)) return CMP_E_BUFFER;
    if (!(isfinite(cfg->transfer_timeout_s) && cfg->transfer_timeout_s > 0) ||
        cfg->max_transfer_bytes < 1 || !(cfg->node_change_s > 0) || cfg->n_command < -1 ||
        cfg->command_node < -1)
        return CMP_E_OPTION;
    for (int k = 0; k < CMP_TELEM_MAX_ESC; k++)
        if (cfg->esc_to_motor[k] < -1 || cfg->expected_node[k] < -1) return CMP_E_OPTION;
    if (!crc_ready) crc_init_table(); /* idempotent: a race writes the same values */
    cmp_telem *d = mem;
    memset(d, 0, sizeof *d);
    d->cfg = *cfg;
    d->next_sweep = -INFINITY;
    d->seed[0] = signature_crc(0xA9AF28AEA2FBB254ull);
    d->seed[1] = signature_crc(0x217F5C87D7EC951Dull);
    d->seed[2] = signature_crc(0x0F0868D0C1A7C6F1ull);
    for (int k = 0; k < N_TYPES; k++)
        for (int n = 0; n < N_NODES; n++) {
            d->rx[k][n].tid = -1;
            d->rx[k][n].last_tid = -1;
            d->rx[k][n].last_t = -INFINITY;
        }
    for (int k = 0; k < CMP_TELEM_MAX_ESC; k++) d->idx[k].owner = -1;
    *out = d;
    return CMP_OK;
}

const cmp_telem_counts *cmp_telem_counts_of(const cmp_telem *d) { return &d->c; }

static void reading(const transfer *tr, int motor, uint32_t source, cmp_input *in) {
    memset(in, 0, sizeof *in);
    in->t = tr->t;
    in->throttle = NAN;
    in->age = NAN;
    if (tr->valid) { /* adapters.esc_reading: never numbers made from inf or NaN fields */
        in->rpm = (double)tr->rpm;
        in->voltage = tr->voltage;
        in->current = tr->current;
        in->temperature = tr->temperature_k - 273.15; /* celsius_from_kelvin */
    } else {
        in->rpm = in->voltage = in->current = in->temperature = NAN;
    }
    in->error_count = (int64_t)tr->error_count;
    in->kind = CMP_IN_READING;
    in->motor = motor;
    in->flags = CMP_INF_ERROR_COUNT | source;
    in->node = tr->node;
}

int cmp_telem_feed(cmp_telem *d, const cmp_can_frame *f, double t, cmp_input *out,
                   double *source_t, int32_t *power_pct) {
    d->c.frames++;
    const uint64_t refused = d->c.rejections[CMP_DC_STALE] + d->c.rejections[CMP_DC_DUPLICATE];
    transfer tr;
    if (!decode(d, f, t, &tr)) {
        /* an esc.Status transfer id going back or repeating: a second device with this id */
        if (d->c.rejections[CMP_DC_STALE] + d->c.rejections[CMP_DC_DUPLICATE] != refused &&
            ((f->can_id >> 7) & 0x1FFFFu) == ESC_STATUS_ID << 1)
            sources_clash(d, (int)(f->can_id & 0x7Fu), t);
        return 0;
    }
    if (tr.type == 0) {
        const int motor = d->cfg.esc_to_motor[tr.esc];
        if (motor < 0) {
            d->c.unmapped++;
            return 0;
        }
        d->c.readings++;
        const uint32_t source = sources_check(d, tr.esc, tr.node, tr.t);
        reading(&tr, motor, source, out);
        source_t[0] = f->t;
        if (power_pct) power_pct[0] = tr.power;
        return 1;
    }
    if (tr.type == 1) {
        if (d->cfg.command_node >= 0 && tr.node != d->cfg.command_node) {
            d->c.foreign_commands++;
            return 0;
        }
        int n = tr.n_cmd, k = 0;
        if (d->cfg.n_command >= 0 && d->cfg.n_command < n) n = d->cfg.n_command;
        for (int i = 0; i < n; i++) {
            const int motor = d->cfg.esc_to_motor[i];
            if (motor < 0) {
                d->c.unmapped++;
                continue;
            }
            cmp_input *in = &out[k];
            memset(in, 0, sizeof *in);
            in->t = tr.t;
            /* adapters.setpoints: cmd / 8191 clipped to [0, 1] (the motors do not reverse) */
            in->throttle = tr.cmd[i] <= 0 ? 0.0 : tr.cmd[i] >= 8191 ? 1.0 : tr.cmd[i] / 8191.0;
            in->kind = CMP_IN_SETPOINT;
            in->motor = motor;
            in->node = -1;
            source_t[k] = f->t;
            if (power_pct) power_pct[k] = -1;
            k++;
        }
        d->c.setpoints += (uint64_t)k;
        return k;
    }
    d->c.node_status++;
    d->c.nodes_seen[tr.node >> 6] |= 1ull << (tr.node & 63);
    return 0;
}
