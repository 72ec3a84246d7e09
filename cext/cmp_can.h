/* DroneCAN on the live path, in C: CAN frames, their transports, the DroneCAN decoder and the
 * telemetry decoder that turns frames into the detector engine's inputs (issue 29: no Python per
 * CAN frame).
 *
 * Three parts, each usable alone, all with caller-owned memory and no allocation:
 *
 * - cmp_can_frame: one classic CAN frame as an interface delivered it, with its receive stamp.
 * - transports (cmp_canio.c): frames from a SocketCAN CAN_RAW socket (recvmmsg, the kernel's
 *   receive stamps) and from a socketcand TCP stream in rawmode (the text protocol parsed here).
 * - cmp_telem (cmp_dronecan.c): the DroneCAN decoder (reassembly, toggle, transfer id, CRC and
 *   payload checks, exactly companion/io/dronecan/decoder.py's, rejection for rejection), the
 *   three message parsers (esc.Status, esc.RawCommand, NodeStatus), the ESC index -> motor map,
 *   the flight controller's node check and companion/io/dronecan/esc_sources.py's source
 *   checks, with companion/io/dronecan/can_bus.py TelemetryDecoder's counts. Its output is the
 *   engine's own input record (cmp_engine.h cmp_input), ready for cmp_engine_step.
 *
 * The Python modules named above stay the reference: tests hold the C path to them on the fuzz
 * corpus, the golden vectors and random traffic, record for record and count for count. */
#ifndef CMP_CAN_H
#define CMP_CAN_H

#include <stddef.h>
#include <stdint.h>

#include "cmp_engine.h"

#ifdef __cplusplus
extern "C" {
#endif

/* ---- frames ------------------------------------------------------------------------------ */

#define CMP_CF_EXTENDED 1u /* a 29-bit id (DroneCAN uses only those) */
#define CMP_CF_ERROR 2u    /* the interface reported an error frame */
#define CMP_CF_REMOTE 4u   /* a remote-transmission-request frame */
#define CMP_CF_FD 8u       /* a CAN FD frame (refused: DroneCAN over classic CAN only) */

typedef struct {
    double t;        /* the interface's receive stamp, s (wall clock on SocketCAN, socketcand) */
    uint32_t can_id; /* the identifier (29 or 11 bits; no flag bits; >= 2^29 is bad_id) */
    uint8_t flags;   /* CMP_CF_* */
    uint8_t dlc;     /* the DLC as the interface reported it (the data length for FD frames) */
    uint8_t n;       /* data bytes the frame carried (0..64); at most 8 are kept in data */
    uint8_t pad;
    uint8_t data[8];
} cmp_can_frame; /* 24 bytes */

/* ---- transports (cmp_canio.c) ------------------------------------------------------------ */

/* SocketCAN (Linux; elsewhere both return -ENOSYS). */
#define CMP_SOCKETCAN_BATCH 64 /* frames one cmp_socketcan_read call takes at most */
/* The receive buffer asked for (SO_RCVBUFFORCE if the process may, else SO_RCVBUF, which the
 * kernel caps at net.core.rmem_max; the kernel doubles the value for its bookkeeping). Each
 * frame is charged its sk_buff's truesize (several hundred bytes up to about 1 KB, not the 16
 * data bytes), so the default (rmem_default 208 KiB, charged 416 KiB: some 400-600 frames) is
 * a third of a second of the filtered telemetry of 4 ESCs (about 1,300 frames/s) and 60 ms of a
 * saturated 1 Mbit/s bus: a longer stall of the reader and the kernel drops frames (counted by
 * SO_RXQ_OVFL). 512 KiB (1 MiB charged: some 1,000-1,500 frames) covers about a second of
 * telemetry, the order of the live path's lag limit, and not more: older input is dropped
 * anyway. deploy/check-vcan.sh measures how many frames fit on the machine at hand. */
#define CMP_SOCKETCAN_RCVBUF (512 * 1024)
/* Enable the kernel's receive stamps (SO_TIMESTAMPNS) and its count of frames dropped for a
 * full receive buffer (SO_RXQ_OVFL), and ask for CMP_SOCKETCAN_RCVBUF on a CAN_RAW socket.
 * 0, or -errno (SO_TIMESTAMPNS refused: not a socket; the rest is best effort). */
int cmp_socketcan_setup(int fd);
/* Up to min(max, CMP_SOCKETCAN_BATCH) frames that are waiting on a CAN_RAW socket (one
 * recvmmsg call, MSG_DONTWAIT), each stamped with the kernel's receive time (CLOCK_REALTIME, s,
 * as python-can computes it: seconds + nanoseconds * 1e-9). The id without its flag bits
 * (CAN_EFF_MASK or CAN_SFF_MASK), the flags from CAN_EFF/RTR/ERR_FLAG, a CAN FD frame (if the
 * socket delivers one) marked CMP_CF_FD with dlc = n = its length. The number read (0: none
 * waiting), or -errno (ENETDOWN: the interface went down; the socket failed). */
int cmp_socketcan_read(int fd, cmp_can_frame *out, int max);
/* The same, and *drops (if not NULL) set to the kernel's count of frames this socket lost to a
 * full receive buffer (SO_RXQ_OVFL; cumulative since the socket opened) as the newest frame
 * read carried it; unchanged when no frame was read. */
int cmp_socketcan_read_drops(int fd, cmp_can_frame *out, int max, uint32_t *drops);

/* socketcand rawmode: "< frame ID SECONDS.USECONDS DATA >" messages in a TCP byte stream
 * (python-can's socketcand interface and companion/sitl/socketcand_relay.py speak it), frames
 * exactly as python-can's convert_ascii_message_to_can_message makes them: ID hex, 3 digits a
 * standard id and any other length an extended one; DATA hex pairs (none: an empty field);
 * "< error ID SECONDS >" an error frame (extended, id & 0x1FFFFFFF, one data byte 0). A message
 * runs from '<' to the next '>'; a '<' before that '>' starts a new one (the unfinished one is
 * bad). Split across feeds at any byte, it is kept until its end arrives. One that does not
 * parse is counted in bad and skipped, as is each run of stray bytes between messages (other
 * than whitespace); other well-formed messages ("< ok >", "< error TEXT >") are counted in
 * other; one longer than CMP_SCD_BUF bytes is counted in overflow and dropped up to its end.
 * Stricter than Python's int() and float() on spellings no server writes (a sign, '_', "0x",
 * an exponent, "inf"): those are bad. */
#define CMP_SCD_BUF 4096
#define CMP_SCD_MIN_MSG 13 /* the shortest message that makes a frame: "< error 1 1 >" */
typedef struct {
    char buf[CMP_SCD_BUF];
    size_t len;   /* bytes held of an unfinished message (buf[0] is its '<') */
    int state;    /* between messages, in one, or dropping an overlong one */
    int stray;    /* stray bytes seen since the last message */
    uint64_t frames, bad, other, overflow; /* overflow: messages longer than CMP_SCD_BUF */
    uint64_t lost; /* frames parsed beyond max, dropped */
} cmp_scd_parser;
void cmp_scd_init(cmp_scd_parser *p);
/* Consume all n bytes of the stream, writing the frames they complete to out, up to max;
 * frames beyond max are counted in lost and dropped (never held: the parser's memory is
 * bounded). n bytes complete at most n / CMP_SCD_MIN_MSG + 1 frames: a caller that gives max
 * that large, or reads at most (max - 1) * CMP_SCD_MIN_MSG bytes at a time, loses none. The
 * number written. Never fails. */
size_t cmp_scd_feed(cmp_scd_parser *p, const char *data, size_t n, cmp_can_frame *out,
                    size_t max);

/* ---- the DroneCAN decoder and the telemetry decoder (cmp_dronecan.c) ---------------------- */

/* The decoder's rejection reasons, in this order (the names companion/io/dronecan/decoder.py
 * counts; CMP_DC_REASON_NAMES gives them as text). */
enum {
    CMP_DC_ERROR_FRAME,
    CMP_DC_REMOTE_FRAME,
    CMP_DC_STANDARD_ID,
    CMP_DC_FD_FRAME,
    CMP_DC_BAD_DLC,
    CMP_DC_BAD_ID,
    CMP_DC_SERVICE_FRAME,
    CMP_DC_ANONYMOUS,
    CMP_DC_UNKNOWN_TYPE,
    CMP_DC_WRONG_TOGGLE,
    CMP_DC_SHORT_FRAME,
    CMP_DC_DUPLICATE,
    CMP_DC_STALE,
    CMP_DC_INCOMPLETE,
    CMP_DC_MISSING_START,
    CMP_DC_OUT_OF_ORDER,
    CMP_DC_ID_MISMATCH,
    CMP_DC_OVERSIZE,
    CMP_DC_TIMEOUT,
    CMP_DC_BAD_CRC,
    CMP_DC_BAD_PAYLOAD,
    CMP_DC_NONFINITE,
    CMP_DC_N_REASONS /* the payload parsers' own reasons are mapped onto bad_payload */
};
extern const char *const CMP_DC_REASON_NAMES[CMP_DC_N_REASONS];

#define CMP_TELEM_MAX_ESC 32  /* esc.Status esc_index is uint5; RawCommand has at most 20 */
#define CMP_TELEM_MAX_OUT 20  /* inputs one frame can complete (a RawCommand's set-points) */

typedef struct {
    int32_t esc_to_motor[CMP_TELEM_MAX_ESC]; /* ESC index -> motor, -1: not mapped */
    int32_t expected_node[CMP_TELEM_MAX_ESC]; /* ESC index -> node the params expect, -1 learn */
    int32_t n_command;        /* RawCommand elements kept (-1: all) */
    int32_t command_node;     /* the flight controller's node (-1: any) */
    double node_change_s;     /* EscSources change_after_s */
    double transfer_timeout_s; /* Decoder transfer_timeout_s */
    int32_t max_transfer_bytes; /* Decoder max_transfer_bytes */
} cmp_telem_config;

typedef struct {
    uint64_t frames, accepted, readings, setpoints, node_status, unmapped, foreign_commands,
        conflicting_readings, node_changes;
    uint64_t rejections[CMP_DC_N_REASONS];
    uint64_t nodes_seen[2];   /* bit n: a NodeStatus from node n arrived */
    char last_conflict[640];  /* EscSources.last_conflict, the same words ("" if none): room
                               * for "nodes 1, 2, ..., 127 report ESC 31" */
    char last_change[160];    /* EscSources.last_change */
} cmp_telem_counts;

typedef struct cmp_telem cmp_telem;
size_t cmp_telem_bytes(void);
/* The decoder in mem (cmp_telem_bytes long, 8-byte aligned), no transfer in progress.
 * CMP_E_OPTION: a timeout or size out of range (as the Python constructors refuse). */
cmp_status cmp_telem_init(cmp_telem **out, const cmp_telem_config *cfg, void *mem, size_t bytes);
/* One frame: f->t is the interface's stamp (kept in *source_t of each record), t the frame's time
 * on the reader's monotonic clock (the records' t, and the decoder's time). Writes the inputs
 * it completes (0..CMP_TELEM_MAX_OUT) to out, source_t and power_pct (esc.Status'
 * power_rating_pct for a reading, -1 for a set-point; power_pct may be NULL): a CMP_IN_READING for an esc.Status
 * of a mapped ESC (rpm, V, A, degC; NaN values if nonfinite; error_count with
 * CMP_INF_ERROR_COUNT; CMP_INF_CONFLICT / CMP_INF_NODE_CHANGED from the source checks; node),
 * one CMP_IN_SETPOINT per mapped motor of an esc.RawCommand (throttle cmd/8191 clipped to
 * [0, 1], NaN if invalid). Returns how many. Never fails. */
int cmp_telem_feed(cmp_telem *d, const cmp_can_frame *f, double t, cmp_input *out,
                   double *source_t, int32_t *power_pct);
/* Abandon transfers older than the timeout at t (Decoder.expire). */
void cmp_telem_expire(cmp_telem *d, double t);
const cmp_telem_counts *cmp_telem_counts_of(const cmp_telem *d);

#ifdef __cplusplus
}
#endif
#endif
