/* FROZEN: firmware_bridge/c/rcvlink.h as released for protocol version 2 (commit b8332d4), byte for
 * byte below this comment. Not for firmware: tests/firmware_bridge/test_versions.py builds it to show
 * what a controller still running version 2 does with version 3 frames (PROTOCOL.md section 6). */
/*
 * rcvlink.h - the rcvpose-edge serial pose protocol, version 2 (PROTOCOL.md).
 *
 * Header-only C99, no malloc, no libc beyond <stdint.h>/<stddef.h>/<string.h>.
 * Receive: feed bytes one at a time to rcvl_parse_byte(); it returns 1 when a
 * complete frame passed every check (COBS, length, CRC-32C first, version,
 * type, payload length, field values) and fills the message.
 * Send: rcvl_encode() (any message) or the helpers for the controller ->
 * host messages (PING, SET_RATE, SELECT_OBJECTS).
 *
 * Wire frame: 0x00 | COBS(header(8) | payload | CRC-32C LE(4)) | 0x00,
 * all fields little-endian, floats IEEE-754 binary32; at most 65 bytes (POSE).
 * Version 2 added POSE.frame (enum rcvl_frame: camera or robot base frame);
 * frames of any other version are refused (RCVL_BAD_VERSION).
 */
#ifndef RCVLINK_H
#define RCVLINK_H

#include <stddef.h>
#include <stdint.h>
#include <string.h>

#define RCVL_VERSION 2u
#define RCVL_HEADER_SIZE 8u
#define RCVL_CRC_SIZE 4u
#define RCVL_MAX_BODY 62u     /* header + payload + CRC (POSE: 8 + 50 + 4) */
#define RCVL_MAX_ENCODED 63u  /* COBS-encoded body */
#define RCVL_MAX_FRAME 65u    /* with both 0x00 delimiters (a POSE frame) */
#define RCVL_MAX_SELECTED 24u
#define RCVL_QUAT_NORM2_TOL 2e-3f /* binary32 0x3B03126F; PROTOCOL.md section 4 */
#define RCVL_CRC32C_CHECK 0xE3069283u /* CRC-32C of "123456789" */

/* The wire floats are binary32: refuse to build where float is not 4 bytes. */
typedef char rcvl_float_must_be_32_bit[(sizeof(float) == 4) ? 1 : -1];

enum rcvl_type {
    RCVL_HEARTBEAT = 0x01,      /* host -> controller */
    RCVL_POSE = 0x02,           /* host -> controller */
    RCVL_STATUS = 0x03,         /* host -> controller */
    RCVL_PONG = 0x04,           /* host -> controller */
    RCVL_PING = 0x10,           /* controller -> host */
    RCVL_SET_RATE = 0x11,       /* controller -> host */
    RCVL_SELECT_OBJECTS = 0x12  /* controller -> host */
};

enum rcvl_object_status {
    RCVL_OBJ_OK = 0,
    RCVL_OBJ_NOT_FOUND = 1,
    RCVL_OBJ_LOW_CONFIDENCE = 2,
    RCVL_OBJ_ERROR = 3
};

/* POSE.frame: the coordinate frame of t and q (as MAVLink's MAV_FRAME).
 * 2..255 are reserved: a POSE with a frame this header does not know is
 * refused (RCVL_BAD_VALUE), so a pose is never used in the wrong frame. */
enum rcvl_frame {
    RCVL_FRAME_CAMERA = 0, /* camera optical frame: x right, y down, z forward */
    RCVL_FRAME_BASE = 1    /* robot base frame (the host applied camera_to_base) */
};
#define RCVL_FRAME_LAST RCVL_FRAME_BASE

enum rcvl_link_state {
    RCVL_STATE_STARTING = 0,
    RCVL_STATE_RUNNING = 1,
    RCVL_STATE_PAUSED = 2,
    RCVL_STATE_DEGRADED = 3,
    RCVL_STATE_ERROR = 4,
    RCVL_STATE_STOPPING = 5
};

enum rcvl_error_flag {
    RCVL_FLAG_QUEUE_OVERFLOW = 1u << 0,
    RCVL_FLAG_LINK_RESTORED = 1u << 1,
    RCVL_FLAG_RX_ERRORS = 1u << 2,
    RCVL_FLAG_CAMERA = 1u << 3,
    RCVL_FLAG_INFERENCE = 1u << 4,
    RCVL_FLAG_CONFIG = 1u << 5
};

typedef struct {
    uint8_t state;          /* enum rcvl_link_state */
    uint16_t error_flags;   /* enum rcvl_error_flag bits; 8..15 application */
    float rate_limit_hz;    /* 0 = unlimited */
    float pose_rate_hz;     /* measured since the previous heartbeat */
    uint32_t poses_dropped; /* cumulative */
} rcvl_heartbeat_t;

typedef struct {
    uint16_t obj_id;
    uint8_t status;          /* enum rcvl_object_status */
    uint16_t confidence_q16; /* confidence = confidence_q16 / 65535 */
    uint32_t frame_seq;
    uint64_t capture_ts_us;
    uint32_t latency_us;
    float t[3];    /* metres, in `frame` */
    float q[4];    /* unit quaternion w, x, y, z, in `frame` */
    uint8_t frame; /* enum rcvl_frame */
} rcvl_pose_t;

typedef struct {
    uint16_t obj_id;
    uint8_t status;
    uint16_t confidence_q16;
    uint32_t frame_seq;
    uint64_t capture_ts_us;
} rcvl_status_t;

typedef struct {
    uint32_t nonce;
    uint32_t ping_timestamp_us;
} rcvl_pong_t;

typedef struct {
    uint32_t nonce;
} rcvl_ping_t;

typedef struct {
    float rate_hz; /* 0 pauses poses */
} rcvl_set_rate_t;

typedef struct {
    uint8_t count; /* 0 = all objects */
    uint16_t obj_ids[RCVL_MAX_SELECTED];
} rcvl_select_objects_t;

typedef struct {
    uint8_t version;
    uint8_t type; /* enum rcvl_type */
    uint16_t seq;
    uint32_t timestamp_us; /* sender clock, modulo 2^32 */
    union {
        rcvl_heartbeat_t heartbeat;
        rcvl_pose_t pose;
        rcvl_status_t status;
        rcvl_pong_t pong;
        rcvl_ping_t ping;
        rcvl_set_rate_t set_rate;
        rcvl_select_objects_t select_objects;
    } u;
} rcvl_message_t;

/* Why a frame was refused; also the index into rcvl_counters_t.bad. */
typedef enum {
    RCVL_OK = 0,
    RCVL_BAD_COBS,
    RCVL_BAD_TOO_LONG,
    RCVL_BAD_TOO_SHORT,
    RCVL_BAD_CRC,
    RCVL_BAD_VERSION,
    RCVL_BAD_TYPE,
    RCVL_BAD_LENGTH,
    RCVL_BAD_VALUE,
    RCVL_NUM_RESULTS
} rcvl_result_t;

typedef struct {
    uint32_t bytes;
    uint32_t frames_ok;
    uint32_t frames_bad;
    uint32_t bad[RCVL_NUM_RESULTS]; /* bad[RCVL_OK] stays 0 */
} rcvl_counters_t;

typedef struct {
    uint8_t body[RCVL_MAX_BODY];
    uint8_t len;          /* decoded body bytes so far */
    uint8_t encoded_len;  /* encoded bytes since the last 0x00 */
    uint8_t run_left;     /* data bytes left in the current COBS run */
    uint8_t zero_pending; /* the run ended below 0xFF: a 0x00 if another run follows */
    uint8_t overflow;     /* too long: skip to the next 0x00 */
    rcvl_result_t last_result;
    rcvl_counters_t counters;
} rcvl_parser_t;

/* Counter name as in the JSON and Python Decoder ("bad_crc", ...). */
static inline const char *rcvl_result_name(rcvl_result_t r) {
    switch (r) {
    case RCVL_OK: return "ok";
    case RCVL_BAD_COBS: return "bad_cobs";
    case RCVL_BAD_TOO_LONG: return "bad_too_long";
    case RCVL_BAD_TOO_SHORT: return "bad_too_short";
    case RCVL_BAD_CRC: return "bad_crc";
    case RCVL_BAD_VERSION: return "bad_version";
    case RCVL_BAD_TYPE: return "bad_type";
    case RCVL_BAD_LENGTH: return "bad_length";
    case RCVL_BAD_VALUE: return "bad_value";
    default: return "unknown";
    }
}

/* ------------------------------------------------------------ CRC-32C */
/* Castagnoli: reflected poly 0x82F63B78, init and xorout 0xFFFFFFFF.
 * Bitwise (no 1 KiB table): ~8 shifts per byte, ~500 per POSE frame. */
static inline uint32_t rcvl_crc32c_update(uint32_t reg, const uint8_t *data, size_t n) {
    size_t i;
    int k;
    for (i = 0; i < n; i++) {
        reg ^= data[i];
        for (k = 0; k < 8; k++)
            reg = (reg >> 1) ^ (0x82F63B78u & (0u - (reg & 1u)));
    }
    return reg;
}

static inline uint32_t rcvl_crc32c(const uint8_t *data, size_t n) {
    return rcvl_crc32c_update(0xFFFFFFFFu, data, n) ^ 0xFFFFFFFFu;
}

/* --------------------------------------------------- little-endian I/O */
static inline uint16_t rcvl_rd16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static inline uint32_t rcvl_rd32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static inline uint64_t rcvl_rd64(const uint8_t *p) {
    return (uint64_t)rcvl_rd32(p) | ((uint64_t)rcvl_rd32(p + 4) << 32);
}
static inline float rcvl_rdf(const uint8_t *p) {
    uint32_t u = rcvl_rd32(p);
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}
static inline void rcvl_wr16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}
static inline void rcvl_wr32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}
static inline void rcvl_wr64(uint8_t *p, uint64_t v) {
    rcvl_wr32(p, (uint32_t)v);
    rcvl_wr32(p + 4, (uint32_t)(v >> 32));
}
static inline void rcvl_wrf(uint8_t *p, float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    rcvl_wr32(p, u);
}

/* ------------------------------------------------------- field checks */
static inline int rcvl_finite(float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    return (u & 0x7F800000u) != 0x7F800000u; /* exponent all ones: inf or NaN */
}

static inline int rcvl_nonneg_finite(float f) { return rcvl_finite(f) && !(f < 0.0f); }

/* |q|^2 - 1 within RCVL_QUAT_NORM2_TOL, in binary32 and in this order (PROTOCOL.md
 * section 4): d = (((w*w + x*x) + y*y) + z*z) - 1, each step rounded to float, the
 * same arithmetic as the Python side. One operation per statement: ISO C (-std=c99)
 * then rounds at every assignment and never fuses a*b+c; under -std=gnu* GCC may
 * emit FMA on FPUs that have it, so build with -ffp-contract=off. NaN is refused. */
static inline int rcvl_quat_norm_ok(const float q[4]) {
    float n2, sq, d;
    n2 = q[0] * q[0];
    sq = q[1] * q[1];
    n2 = n2 + sq;
    sq = q[2] * q[2];
    n2 = n2 + sq;
    sq = q[3] * q[3];
    n2 = n2 + sq;
    d = n2 - 1.0f;
    return d <= RCVL_QUAT_NORM2_TOL && d >= -RCVL_QUAT_NORM2_TOL;
}

static inline size_t rcvl_payload_size(const rcvl_message_t *m) {
    switch (m->type) {
    case RCVL_HEARTBEAT: return 15;
    case RCVL_POSE: return 50;
    case RCVL_STATUS: return 17;
    case RCVL_PONG: return 8;
    case RCVL_PING: return 4;
    case RCVL_SET_RATE: return 4;
    case RCVL_SELECT_OBJECTS: return 1u + 2u * m->u.select_objects.count;
    default: return 0;
    }
}

/* The value rules shared by senders and receivers (PROTOCOL.md, "Field rules"). */
static inline rcvl_result_t rcvl_check_values(const rcvl_message_t *m) {
    int i;
    switch (m->type) {
    case RCVL_POSE: {
        const rcvl_pose_t *p = &m->u.pose;
        if (p->status > RCVL_OBJ_ERROR) return RCVL_BAD_VALUE;
        if (p->frame > RCVL_FRAME_LAST) return RCVL_BAD_VALUE;
        for (i = 0; i < 3; i++)
            if (!rcvl_finite(p->t[i])) return RCVL_BAD_VALUE;
        for (i = 0; i < 4; i++)
            if (!rcvl_finite(p->q[i])) return RCVL_BAD_VALUE;
        return rcvl_quat_norm_ok(p->q) ? RCVL_OK : RCVL_BAD_VALUE;
    }
    case RCVL_STATUS:
        return m->u.status.status > RCVL_OBJ_ERROR ? RCVL_BAD_VALUE : RCVL_OK;
    case RCVL_HEARTBEAT:
        if (m->u.heartbeat.state > RCVL_STATE_STOPPING) return RCVL_BAD_VALUE;
        if (!rcvl_nonneg_finite(m->u.heartbeat.rate_limit_hz)) return RCVL_BAD_VALUE;
        if (!rcvl_nonneg_finite(m->u.heartbeat.pose_rate_hz)) return RCVL_BAD_VALUE;
        return RCVL_OK;
    case RCVL_SET_RATE:
        return rcvl_nonneg_finite(m->u.set_rate.rate_hz) ? RCVL_OK : RCVL_BAD_VALUE;
    case RCVL_SELECT_OBJECTS:
        return m->u.select_objects.count > RCVL_MAX_SELECTED ? RCVL_BAD_VALUE : RCVL_OK;
    case RCVL_PONG:
    case RCVL_PING:
        return RCVL_OK;
    default:
        return RCVL_BAD_TYPE;
    }
}

/* ----------------------------------------------------------- decoding */
/* Check and parse one COBS-decoded body. The CRC is checked before any
 * other byte is looked at; m is meaningful only when the result is RCVL_OK. */
static inline rcvl_result_t rcvl_decode_body(const uint8_t *b, size_t n, rcvl_message_t *m) {
    const uint8_t *pl;
    size_t plen;
    int i;
    if (n > RCVL_MAX_BODY) return RCVL_BAD_TOO_LONG;
    if (n < RCVL_HEADER_SIZE + RCVL_CRC_SIZE) return RCVL_BAD_TOO_SHORT;
    if (rcvl_crc32c(b, n - RCVL_CRC_SIZE) != rcvl_rd32(b + n - RCVL_CRC_SIZE)) return RCVL_BAD_CRC;
    if (b[0] != RCVL_VERSION) return RCVL_BAD_VERSION;
    pl = b + RCVL_HEADER_SIZE;
    plen = n - RCVL_HEADER_SIZE - RCVL_CRC_SIZE;
    m->version = b[0];
    m->type = b[1];
    m->seq = rcvl_rd16(b + 2);
    m->timestamp_us = rcvl_rd32(b + 4);
    switch (m->type) {
    case RCVL_HEARTBEAT:
    case RCVL_POSE:
    case RCVL_STATUS:
    case RCVL_PONG:
    case RCVL_PING:
    case RCVL_SET_RATE:
        if (plen != rcvl_payload_size(m)) return RCVL_BAD_LENGTH;
        break;
    case RCVL_SELECT_OBJECTS:
        if (plen < 1 || plen != 1u + 2u * pl[0]) return RCVL_BAD_LENGTH;
        break;
    default:
        return RCVL_BAD_TYPE;
    }
    switch (m->type) {
    case RCVL_HEARTBEAT:
        m->u.heartbeat.state = pl[0];
        m->u.heartbeat.error_flags = rcvl_rd16(pl + 1);
        m->u.heartbeat.rate_limit_hz = rcvl_rdf(pl + 3);
        m->u.heartbeat.pose_rate_hz = rcvl_rdf(pl + 7);
        m->u.heartbeat.poses_dropped = rcvl_rd32(pl + 11);
        break;
    case RCVL_POSE:
        m->u.pose.obj_id = rcvl_rd16(pl);
        m->u.pose.status = pl[2];
        m->u.pose.confidence_q16 = rcvl_rd16(pl + 3);
        m->u.pose.frame_seq = rcvl_rd32(pl + 5);
        m->u.pose.capture_ts_us = rcvl_rd64(pl + 9);
        m->u.pose.latency_us = rcvl_rd32(pl + 17);
        for (i = 0; i < 3; i++) m->u.pose.t[i] = rcvl_rdf(pl + 21 + 4 * i);
        for (i = 0; i < 4; i++) m->u.pose.q[i] = rcvl_rdf(pl + 33 + 4 * i);
        m->u.pose.frame = pl[49];
        break;
    case RCVL_STATUS:
        m->u.status.obj_id = rcvl_rd16(pl);
        m->u.status.status = pl[2];
        m->u.status.confidence_q16 = rcvl_rd16(pl + 3);
        m->u.status.frame_seq = rcvl_rd32(pl + 5);
        m->u.status.capture_ts_us = rcvl_rd64(pl + 9);
        break;
    case RCVL_PONG:
        m->u.pong.nonce = rcvl_rd32(pl);
        m->u.pong.ping_timestamp_us = rcvl_rd32(pl + 4);
        break;
    case RCVL_PING:
        m->u.ping.nonce = rcvl_rd32(pl);
        break;
    case RCVL_SET_RATE:
        m->u.set_rate.rate_hz = rcvl_rdf(pl);
        break;
    default: /* RCVL_SELECT_OBJECTS */
        if (pl[0] > RCVL_MAX_SELECTED) return RCVL_BAD_VALUE; /* cannot fit; kept for clarity */
        m->u.select_objects.count = pl[0];
        for (i = 0; i < pl[0]; i++) m->u.select_objects.obj_ids[i] = rcvl_rd16(pl + 1 + 2 * i);
        break;
    }
    return rcvl_check_values(m);
}

static inline void rcvl_parser_reset_frame(rcvl_parser_t *p) {
    p->len = 0;
    p->encoded_len = 0;
    p->run_left = 0;
    p->zero_pending = 0;
    p->overflow = 0;
}

static inline void rcvl_parser_init(rcvl_parser_t *p) {
    memset(p, 0, sizeof *p);
    p->last_result = RCVL_OK;
}

/* Feed one byte. Returns 1 when it completed a valid frame (m filled),
 * 0 otherwise; refused frames are counted in p->counters and their reason
 * left in p->last_result. Constant time per byte except at a 0x00 (CRC). */
static inline int rcvl_parse_byte(rcvl_parser_t *p, uint8_t byte, rcvl_message_t *m) {
    rcvl_result_t r;
    p->counters.bytes++;
    if (byte == 0x00) {
        if (p->encoded_len == 0 && !p->overflow) return 0; /* empty frame: delimiter pair */
        if (p->overflow)
            r = RCVL_BAD_TOO_LONG;
        else if (p->run_left != 0)
            r = RCVL_BAD_COBS; /* the last run promised more bytes */
        else
            r = rcvl_decode_body(p->body, p->len, m);
        rcvl_parser_reset_frame(p);
        p->last_result = r;
        if (r == RCVL_OK) {
            p->counters.frames_ok++;
            return 1;
        }
        p->counters.frames_bad++;
        p->counters.bad[r]++;
        return 0;
    }
    if (p->overflow) return 0;
    if (p->encoded_len >= RCVL_MAX_ENCODED) {
        p->overflow = 1;
        return 0;
    }
    p->encoded_len++;
    if (p->run_left == 0) { /* a COBS code byte */
        if (p->zero_pending) {
            if (p->len >= RCVL_MAX_BODY) {
                p->overflow = 1;
                return 0;
            }
            p->body[p->len++] = 0x00;
        }
        p->run_left = (uint8_t)(byte - 1u);
        p->zero_pending = (byte != 0xFF);
    } else {
        if (p->len >= RCVL_MAX_BODY) {
            p->overflow = 1;
            return 0;
        }
        p->body[p->len++] = byte;
        p->run_left--;
    }
    return 0;
}

/* ----------------------------------------------------------- encoding */
/* COBS-encode body[0..n) between two 0x00 into out; returns the frame length. */
static inline size_t rcvl_frame(const uint8_t *body, size_t n, uint8_t *out) {
    size_t o = 2, code_pos = 1, i; /* out[1] holds the first code byte */
    uint8_t code = 1;
    out[0] = 0x00;
    for (i = 0; i < n; i++) {
        if (body[i] == 0x00) {
            out[code_pos] = code;
            code_pos = o++;
            code = 1;
        } else {
            out[o++] = body[i];
            if (++code == 0xFF) {
                out[code_pos] = code;
                code_pos = o++;
                code = 1;
            }
        }
    }
    out[code_pos] = code;
    out[o++] = 0x00;
    return o;
}

/* Encode m (version forced to RCVL_VERSION) into out[RCVL_MAX_FRAME].
 * Returns the frame length, or 0 if m breaks a field rule or has an
 * unknown type (nothing is sent then). */
static inline size_t rcvl_encode(const rcvl_message_t *m, uint8_t out[RCVL_MAX_FRAME]) {
    uint8_t b[RCVL_MAX_BODY];
    uint8_t *pl = b + RCVL_HEADER_SIZE;
    size_t plen, n;
    int i;
    if (rcvl_check_values(m) != RCVL_OK) return 0;
    plen = rcvl_payload_size(m);
    if (plen == 0 || RCVL_HEADER_SIZE + plen + RCVL_CRC_SIZE > RCVL_MAX_BODY) return 0;
    b[0] = RCVL_VERSION;
    b[1] = m->type;
    rcvl_wr16(b + 2, m->seq);
    rcvl_wr32(b + 4, m->timestamp_us);
    switch (m->type) {
    case RCVL_HEARTBEAT:
        pl[0] = m->u.heartbeat.state;
        rcvl_wr16(pl + 1, m->u.heartbeat.error_flags);
        rcvl_wrf(pl + 3, m->u.heartbeat.rate_limit_hz);
        rcvl_wrf(pl + 7, m->u.heartbeat.pose_rate_hz);
        rcvl_wr32(pl + 11, m->u.heartbeat.poses_dropped);
        break;
    case RCVL_POSE:
        rcvl_wr16(pl, m->u.pose.obj_id);
        pl[2] = m->u.pose.status;
        rcvl_wr16(pl + 3, m->u.pose.confidence_q16);
        rcvl_wr32(pl + 5, m->u.pose.frame_seq);
        rcvl_wr64(pl + 9, m->u.pose.capture_ts_us);
        rcvl_wr32(pl + 17, m->u.pose.latency_us);
        for (i = 0; i < 3; i++) rcvl_wrf(pl + 21 + 4 * i, m->u.pose.t[i]);
        for (i = 0; i < 4; i++) rcvl_wrf(pl + 33 + 4 * i, m->u.pose.q[i]);
        pl[49] = m->u.pose.frame;
        break;
    case RCVL_STATUS:
        rcvl_wr16(pl, m->u.status.obj_id);
        pl[2] = m->u.status.status;
        rcvl_wr16(pl + 3, m->u.status.confidence_q16);
        rcvl_wr32(pl + 5, m->u.status.frame_seq);
        rcvl_wr64(pl + 9, m->u.status.capture_ts_us);
        break;
    case RCVL_PONG:
        rcvl_wr32(pl, m->u.pong.nonce);
        rcvl_wr32(pl + 4, m->u.pong.ping_timestamp_us);
        break;
    case RCVL_PING:
        rcvl_wr32(pl, m->u.ping.nonce);
        break;
    case RCVL_SET_RATE:
        rcvl_wrf(pl, m->u.set_rate.rate_hz);
        break;
    default: /* RCVL_SELECT_OBJECTS */
        pl[0] = m->u.select_objects.count;
        for (i = 0; i < m->u.select_objects.count; i++) rcvl_wr16(pl + 1 + 2 * i, m->u.select_objects.obj_ids[i]);
        break;
    }
    n = RCVL_HEADER_SIZE + plen;
    rcvl_wr32(b + n, rcvl_crc32c(b, n));
    return rcvl_frame(b, n + RCVL_CRC_SIZE, out);
}

/* Controller -> host helpers; each returns the frame length (0: refused). */
static inline size_t rcvl_encode_ping(uint16_t seq, uint32_t timestamp_us, uint32_t nonce,
                                      uint8_t out[RCVL_MAX_FRAME]) {
    rcvl_message_t m;
    memset(&m, 0, sizeof m);
    m.type = RCVL_PING;
    m.seq = seq;
    m.timestamp_us = timestamp_us;
    m.u.ping.nonce = nonce;
    return rcvl_encode(&m, out);
}

static inline size_t rcvl_encode_set_rate(uint16_t seq, uint32_t timestamp_us, float rate_hz,
                                          uint8_t out[RCVL_MAX_FRAME]) {
    rcvl_message_t m;
    memset(&m, 0, sizeof m);
    m.type = RCVL_SET_RATE;
    m.seq = seq;
    m.timestamp_us = timestamp_us;
    m.u.set_rate.rate_hz = rate_hz;
    return rcvl_encode(&m, out);
}

static inline size_t rcvl_encode_select_objects(uint16_t seq, uint32_t timestamp_us, const uint16_t *obj_ids,
                                                size_t count, uint8_t out[RCVL_MAX_FRAME]) {
    rcvl_message_t m;
    size_t i;
    if (count > RCVL_MAX_SELECTED) return 0;
    memset(&m, 0, sizeof m);
    m.type = RCVL_SELECT_OBJECTS;
    m.seq = seq;
    m.timestamp_us = timestamp_us;
    m.u.select_objects.count = (uint8_t)count;
    for (i = 0; i < count; i++) m.u.select_objects.obj_ids[i] = obj_ids[i];
    return rcvl_encode(&m, out);
}

#endif /* RCVLINK_H */
