/* CAN transports in C: SocketCAN (recvmmsg, the kernel's receive stamps) and socketcand's
 * rawmode text stream. See cmp_can.h; companion/io/dronecan/c_transport.py opens the sockets.
 * No allocation, no Python: the live path's reader thread calls these with the GIL released. */
#define _GNU_SOURCE /* recvmmsg, SO_RXQ_OVFL, strtod_l: declared before any system header */
#include "cmp_can.h"

#include <errno.h>
#include <stdlib.h>
#include <string.h>

#ifdef __linux__
#include <linux/can.h>
#include <linux/can/raw.h>
#include <locale.h>
#include <sys/socket.h>
#include <time.h>
#endif

/* the record layout companion/io/dronecan/frame_array.py's FRAME_DTYPE declares */
typedef char cmp_frame_is_24_bytes[sizeof(cmp_can_frame) == 24 ? 1 : -1];
typedef char cmp_frame_data_at_16[offsetof(cmp_can_frame, data) == 16 ? 1 : -1];

/* ---- SocketCAN ----------------------------------------------------------------------------- */

#ifdef __linux__

int cmp_socketcan_setup(int fd) {
    const int on = 1, rcvbuf = CMP_SOCKETCAN_RCVBUF;
    if (setsockopt(fd, SOL_SOCKET, SO_TIMESTAMPNS, &on, sizeof on) != 0) return -errno;
    /* best effort: a kernel without SO_RXQ_OVFL still delivers frames, only not the count */
    (void)setsockopt(fd, SOL_SOCKET, SO_RXQ_OVFL, &on, sizeof on);
    /* SO_RCVBUFFORCE passes rmem_max with CAP_NET_ADMIN; without it, SO_RCVBUF is capped */
    if (setsockopt(fd, SOL_SOCKET, SO_RCVBUFFORCE, &rcvbuf, sizeof rcvbuf) != 0)
        (void)setsockopt(fd, SOL_SOCKET, SO_RCVBUF, &rcvbuf, sizeof rcvbuf);
    return 0;
}

/* room for a timespec and a uint32 drop count, each in its own control message */
#define CMP_CMSG_ROOM (CMSG_SPACE(sizeof(struct timespec)) + CMSG_SPACE(sizeof(uint32_t)))

/* python-can's seconds + nanoseconds * 1e-9, bit for bit: the volatile keeps the compiler
 * from fusing the product and the sum into one FMA (-ffp-contract=fast), which rounds once */
static double stamp_of(const struct timespec *ts) {
    volatile double frac = (double)ts->tv_nsec * 1e-9;
    return (double)ts->tv_sec + frac;
}

/* one received datagram as a record; 0 if it is no CAN frame (shorter than CAN_MTU) */
static int frame_of(const struct canfd_frame *cf, unsigned len, cmp_can_frame *f) {
    if (len < CAN_MTU) return 0;
    const canid_t id = cf->can_id;
    memset(f, 0, sizeof *f);
    f->flags = (uint8_t)(((id & CAN_EFF_FLAG) ? CMP_CF_EXTENDED : 0u) |
                         ((id & CAN_RTR_FLAG) ? CMP_CF_REMOTE : 0u) |
                         ((id & CAN_ERR_FLAG) ? CMP_CF_ERROR : 0u) |
                         (len >= CANFD_MTU ? CMP_CF_FD : 0u));
    f->can_id = (id & CAN_EFF_FLAG) ? (id & CAN_EFF_MASK) : (id & CAN_SFF_MASK);
    /* can_frame's can_dlc and canfd_frame's len are the same byte */
    const unsigned limit = len >= CANFD_MTU ? CANFD_MAX_DLEN : CAN_MAX_DLEN;
    const unsigned n = cf->len <= limit ? cf->len : limit;
    f->dlc = (uint8_t)cf->len;
    f->n = (uint8_t)n;
    memcpy(f->data, cf->data, n < 8 ? n : 8);
    return 1;
}

int cmp_socketcan_read_drops(int fd, cmp_can_frame *out, int max, uint32_t *drops) {
    if (max <= 0) return 0;
    if (max > CMP_SOCKETCAN_BATCH) max = CMP_SOCKETCAN_BATCH;
    struct canfd_frame cf[CMP_SOCKETCAN_BATCH];
    struct iovec iov[CMP_SOCKETCAN_BATCH];
    struct mmsghdr msg[CMP_SOCKETCAN_BATCH];
    union {
        char room[CMP_CMSG_ROOM];
        struct cmsghdr align;
    } ctl[CMP_SOCKETCAN_BATCH];
    memset(msg, 0, (size_t)max * sizeof msg[0]);
    for (int k = 0; k < max; k++) {
        iov[k].iov_base = &cf[k];
        iov[k].iov_len = sizeof cf[k];
        msg[k].msg_hdr.msg_iov = &iov[k];
        msg[k].msg_hdr.msg_iovlen = 1;
        msg[k].msg_hdr.msg_control = ctl[k].room;
        msg[k].msg_hdr.msg_controllen = sizeof ctl[k].room;
    }
    const int got = recvmmsg(fd, msg, (unsigned)max, MSG_DONTWAIT, NULL);
    if (got < 0) return (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) ? 0 : -errno;
    int n = 0;
    for (int k = 0; k < got; k++) {
        cmp_can_frame *f = &out[n];
        if (!frame_of(&cf[k], msg[k].msg_len, f)) continue;
        int stamped = 0;
        for (struct cmsghdr *c = CMSG_FIRSTHDR(&msg[k].msg_hdr); c != NULL;
             c = CMSG_NXTHDR(&msg[k].msg_hdr, c)) {
            if (c->cmsg_level != SOL_SOCKET) continue;
            if (c->cmsg_type == SCM_TIMESTAMPNS && c->cmsg_len >= CMSG_LEN(sizeof(struct timespec))) {
                struct timespec ts;
                memcpy(&ts, CMSG_DATA(c), sizeof ts);
                f->t = stamp_of(&ts);
                stamped = 1;
            } else if (c->cmsg_type == SO_RXQ_OVFL && drops &&
                       c->cmsg_len >= CMSG_LEN(sizeof(uint32_t))) {
                memcpy(drops, CMSG_DATA(c), sizeof *drops);
            }
        }
        if (!stamped) { /* SO_TIMESTAMPNS was not set: the time of the read, the same clock */
            struct timespec ts;
            clock_gettime(CLOCK_REALTIME, &ts);
            f->t = stamp_of(&ts);
        }
        n++;
    }
    return n;
}

int cmp_socketcan_read(int fd, cmp_can_frame *out, int max) {
    return cmp_socketcan_read_drops(fd, out, max, NULL);
}

#else /* no SocketCAN */

int cmp_socketcan_setup(int fd) {
    (void)fd;
    return -ENOSYS;
}
int cmp_socketcan_read_drops(int fd, cmp_can_frame *out, int max, uint32_t *drops) {
    (void)fd, (void)out, (void)max, (void)drops;
    return -ENOSYS;
}
int cmp_socketcan_read(int fd, cmp_can_frame *out, int max) {
    return cmp_socketcan_read_drops(fd, out, max, NULL);
}

#endif

/* ---- socketcand ---------------------------------------------------------------------------- */

enum { SCD_BETWEEN, SCD_IN, SCD_DROPPING };
enum { SCD_BAD, SCD_OTHER, SCD_FRAME };

void cmp_scd_init(cmp_scd_parser *p) { memset(p, 0, sizeof *p); }

static int hex_value(char c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

/* bytes.fromhex skips ASCII whitespace between byte pairs (a field holds no spaces) */
static int is_ascii_space(char c) { return c == ' ' || (c >= '\t' && c <= '\r'); }

/* the id field: hex digits; the low 32 bits and whether the value went beyond them */
static int parse_id(const char *s, size_t n, uint32_t *low, int *beyond) {
    if (n == 0) return 0;
    uint32_t v = 0;
    int big = 0;
    for (size_t i = 0; i < n; i++) {
        const int d = hex_value(s[i]);
        if (d < 0) return 0;
        big |= (v >> 28) != 0;
        v = (v << 4) | (uint32_t)d;
    }
    *low = v;
    *beyond = big;
    return 1;
}

#ifdef __linux__
/* strtod in the "C" locale whatever the process' locale, made once, lock-free */
static locale_t c_locale(void) {
    static locale_t shared = (locale_t)0;
    locale_t have = __atomic_load_n(&shared, __ATOMIC_ACQUIRE);
    if (have) return have;
    locale_t made = newlocale(LC_NUMERIC_MASK, "C", (locale_t)0);
    if (!made) return (locale_t)0;
    if (!__atomic_compare_exchange_n(&shared, &have, made, 0, __ATOMIC_ACQ_REL,
                                     __ATOMIC_ACQUIRE)) {
        freelocale(made);
        return have;
    }
    return made;
}
#endif

/* the stamp field as Python's float() reads it: digits, an optional '.' and digits, at least
 * one digit. Correctly rounded: M / 10^k is one IEEE rounding of exact operands when M < 2^53
 * and k <= 22 (socketcand's SECONDS.USECONDS always is); longer spellings go to strtod_l. */
static int parse_stamp(const char *s, size_t n, double *t) {
    static const double pow10[23] = {1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,
                                     1e8,  1e9,  1e10, 1e11, 1e12, 1e13, 1e14, 1e15,
                                     1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};
    uint64_t m = 0;
    size_t digits = 0, frac = 0;
    int dot = 0, exact = 1;
    for (size_t i = 0; i < n; i++) {
        if (s[i] == '.' && !dot) {
            dot = 1;
            continue;
        }
        if (s[i] < '0' || s[i] > '9') return 0;
        digits++;
        frac += (size_t)dot;
        if (m >= (UINT64_C(1) << 53) / 10) exact = 0; /* the next digit could pass 2^53 */
        else m = m * 10 + (uint64_t)(s[i] - '0');
    }
    if (digits == 0) return 0;
    if (exact && frac <= 22) {
        *t = (double)m / pow10[frac];
        return 1;
    }
    char z[CMP_SCD_BUF + 1];
    memcpy(z, s, n);
    z[n] = '\0';
#ifdef __linux__
    locale_t c = c_locale();
    *t = c ? strtod_l(z, NULL, c) : strtod(z, NULL);
#else
    *t = strtod(z, NULL);
#endif
    return 1;
}

/* the data field: hex pairs, whitespace between pairs; n is kept whole, data its first 8 */
static int parse_data(const char *s, size_t n, cmp_can_frame *f) {
    size_t bytes = 0;
    for (size_t i = 0; i < n;) {
        if (is_ascii_space(s[i])) {
            i++;
            continue;
        }
        if (i + 1 >= n) return 0;
        const int hi = hex_value(s[i]), lo = hex_value(s[i + 1]);
        if (hi < 0 || lo < 0) return 0;
        if (bytes < 8) f->data[bytes] = (uint8_t)(hi << 4 | lo);
        bytes++;
        i += 2;
    }
    f->n = f->dlc = (uint8_t)(bytes < 255 ? bytes : 255);
    return 1;
}

/* the next field of body up to a single space (Python's str.split(" ")); 0 at the end */
static int next_field(const char **s, const char *end, const char **field, size_t *len) {
    if (*s > end) return 0;
    const char *sp = memchr(*s, ' ', (size_t)(end - *s));
    *field = *s;
    *len = (size_t)((sp ? sp : end) - *s);
    *s = sp ? sp + 1 : end + 1;
    return 1;
}

/* one whole message m[0..len) ('<' ... '>') as python-can converts it */
static int scd_message(const char *m, size_t len, cmp_can_frame *f) {
    if (len < 3 || m[len - 2] != ' ') return SCD_BAD; /* python-can wants " >" */
    if (m[1] != ' ') return SCD_BAD;
    const int frame = len >= 8 && memcmp(m, "< frame ", 8) == 0;
    const int error = !frame && len >= 8 && memcmp(m, "< error ", 8) == 0;
    if (!frame && !error) return SCD_OTHER;
    const char *s = m + 8, *end = m + len - 2; /* the body, m[8:-2] */
    const char *id, *stamp, *data;
    size_t n_id, n_stamp, n_data;
    memset(f, 0, sizeof *f);
    uint32_t low;
    int beyond;
    if (end < s || !next_field(&s, end, &id, &n_id) || !next_field(&s, end, &stamp, &n_stamp) ||
        !parse_id(id, n_id, &low, &beyond) || !parse_stamp(stamp, n_stamp, &f->t))
        return error ? SCD_OTHER : SCD_BAD; /* "< error TEXT >": the server's own error */
    if (error) {
        f->can_id = low & 0x1FFFFFFFu;
        f->flags = CMP_CF_ERROR | CMP_CF_EXTENDED;
        f->dlc = f->n = 1; /* python-can makes one data byte 0 */
        return SCD_FRAME;
    }
    if (!next_field(&s, end, &data, &n_data) || !parse_data(data, n_data, f)) return SCD_BAD;
    /* beyond 32 bits: an id no frame has, which the decoder refuses as bad_id */
    f->can_id = beyond ? UINT32_MAX : low;
    f->flags = n_id != 3 ? CMP_CF_EXTENDED : 0;
    return SCD_FRAME;
}

static void scd_emit(cmp_scd_parser *p, const char *m, size_t len, cmp_can_frame *out,
                     size_t max, size_t *written) {
    cmp_can_frame f;
    switch (scd_message(m, len, &f)) {
    case SCD_FRAME:
        if (*written < max) {
            out[(*written)++] = f;
            p->frames++;
        } else {
            p->lost++;
        }
        break;
    case SCD_OTHER:
        p->other++;
        break;
    default:
        p->bad++;
    }
}

/* index of the first '<' or '>' in data[i..n), or n */
static size_t scan_mark(const char *data, size_t i, size_t n) {
    while (i < n && data[i] != '<' && data[i] != '>') i++;
    return i;
}

size_t cmp_scd_feed(cmp_scd_parser *p, const char *data, size_t n, cmp_can_frame *out,
                    size_t max) {
    size_t i = 0, written = 0;
    while (i < n) {
        if (p->state == SCD_BETWEEN) {
            while (i < n && data[i] != '<') p->stray |= !is_ascii_space(data[i++]);
            if (i == n) break;
            if (p->stray) p->bad++;
            p->stray = 0;
            /* the usual case: the whole message is in data, parsed where it lies */
            const size_t e = scan_mark(data, i + 1, n);
            if (e < n) {
                if (e - i >= CMP_SCD_BUF) p->overflow++;
                else if (data[e] == '>') scd_emit(p, data + i, e - i + 1, out, max, &written);
                else p->bad++; /* '<' again: this one never ended */
                i = data[e] == '>' ? e + 1 : e;
            } else if (n - i < CMP_SCD_BUF) { /* its end is still to come */
                memcpy(p->buf, data + i, n - i);
                p->len = n - i;
                p->state = SCD_IN;
                i = n;
            } else {
                p->state = SCD_DROPPING;
                i = n;
            }
            continue;
        }
        const size_t e = scan_mark(data, i, n);
        if (p->state == SCD_IN && e - i < CMP_SCD_BUF - p->len) {
            memcpy(p->buf + p->len, data + i, e - i);
            p->len += e - i;
        } else {
            p->state = SCD_DROPPING; /* the whole message cannot be held: drop it to its end */
        }
        if (e == n) break;
        if (p->state == SCD_DROPPING) p->overflow++;
        else if (data[e] == '<') p->bad++;
        else {
            p->buf[p->len++] = '>';
            scd_emit(p, p->buf, p->len, out, max, &written);
        }
        p->len = 0;
        p->state = SCD_BETWEEN;
        i = data[e] == '>' ? e + 1 : e;
    }
    return written;
}
