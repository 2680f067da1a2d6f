/*
 * Unit tests of rcvlink.h against the shared vectors (build/rcvlink_vectors.h,
 * generated from the vectors/ JSON files). Built with -fsanitize=address,undefined by
 * `make check` and by tests/firmware_bridge. Prints one line per failure and
 * "ok N checks" at the end; exit status 1 on any failure.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "rcvlink.h"
#include "rcvlink_vectors.h"

static int g_checks = 0, g_failures = 0;

#define CHECK(cond, ...)                                           \
    do {                                                           \
        g_checks++;                                                \
        if (!(cond)) {                                             \
            g_failures++;                                          \
            printf("FAIL %s:%d: %s: ", __FILE__, __LINE__, #cond); \
            printf(__VA_ARGS__);                                   \
            printf("\n");                                          \
        }                                                          \
    } while (0)

static int feq(float a, float b) { return memcmp(&a, &b, sizeof a) == 0; } /* bit-exact, -0 != +0 */

static int msg_equal(const rcvl_message_t *a, const rcvl_message_t *b) {
    int i;
    if (a->version != b->version || a->type != b->type || a->seq != b->seq || a->timestamp_us != b->timestamp_us)
        return 0;
    switch (a->type) {
    case RCVL_POSE: {
        const rcvl_pose_t *p = &a->u.pose, *q = &b->u.pose;
        if (p->obj_id != q->obj_id || p->status != q->status || p->confidence_q16 != q->confidence_q16 ||
            p->frame_seq != q->frame_seq || p->capture_ts_us != q->capture_ts_us || p->latency_us != q->latency_us ||
            p->frame != q->frame || p->instance != q->instance)
            return 0;
        for (i = 0; i < 3; i++)
            if (!feq(p->t[i], q->t[i])) return 0;
        for (i = 0; i < 4; i++)
            if (!feq(p->q[i], q->q[i])) return 0;
        return 1;
    }
    case RCVL_STATUS:
        return a->u.status.obj_id == b->u.status.obj_id && a->u.status.status == b->u.status.status &&
               a->u.status.confidence_q16 == b->u.status.confidence_q16 &&
               a->u.status.frame_seq == b->u.status.frame_seq &&
               a->u.status.capture_ts_us == b->u.status.capture_ts_us && a->u.status.instance == b->u.status.instance;
    case RCVL_HEARTBEAT:
        return a->u.heartbeat.state == b->u.heartbeat.state && a->u.heartbeat.error_flags == b->u.heartbeat.error_flags &&
               feq(a->u.heartbeat.rate_limit_hz, b->u.heartbeat.rate_limit_hz) &&
               feq(a->u.heartbeat.pose_rate_hz, b->u.heartbeat.pose_rate_hz) &&
               a->u.heartbeat.poses_dropped == b->u.heartbeat.poses_dropped;
    case RCVL_PONG:
        return a->u.pong.nonce == b->u.pong.nonce && a->u.pong.ping_timestamp_us == b->u.pong.ping_timestamp_us;
    case RCVL_PING:
        return a->u.ping.nonce == b->u.ping.nonce;
    case RCVL_SET_RATE:
        return feq(a->u.set_rate.rate_hz, b->u.set_rate.rate_hz);
    case RCVL_SELECT_OBJECTS:
        if (a->u.select_objects.count != b->u.select_objects.count) return 0;
        for (i = 0; i < a->u.select_objects.count; i++)
            if (a->u.select_objects.obj_ids[i] != b->u.select_objects.obj_ids[i]) return 0;
        return 1;
    default:
        return 0;
    }
}

/* Feed data byte by byte; store up to cap messages; return how many were decoded. */
static size_t parse_all(rcvl_parser_t *p, const uint8_t *data, size_t n, rcvl_message_t *out, size_t cap) {
    size_t i, k = 0;
    rcvl_message_t m;
    for (i = 0; i < n; i++)
        if (rcvl_parse_byte(p, data[i], &m)) {
            if (k < cap) out[k] = m;
            k++;
        }
    return k;
}

static void test_crc(void) {
    const uint8_t check[] = "123456789";
    CHECK(rcvl_crc32c(check, 9) == RCVL_CRC32C_CHECK, "crc 0x%08X", (unsigned)rcvl_crc32c(check, 9));
    CHECK(RCVL_CRC32C_CHECK == VEC_CRC_CHECK, "header and vectors disagree on the check value");
    CHECK(rcvl_crc32c(check, 0) == 0u, "crc of nothing");
    /* update in two parts == one pass */
    CHECK((rcvl_crc32c_update(rcvl_crc32c_update(0xFFFFFFFFu, check, 4), check + 4, 5) ^ 0xFFFFFFFFu) ==
              RCVL_CRC32C_CHECK, "incremental crc");
}

static void test_messages(void) {
    size_t i;
    for (i = 0; i < VEC_COUNT(VEC_MESSAGES); i++) {
        const vec_message_t *v = &VEC_MESSAGES[i];
        rcvl_parser_t p;
        rcvl_message_t got[2];
        uint8_t frame[RCVL_MAX_FRAME];
        size_t n, len;
        /* bytes -> message */
        rcvl_parser_init(&p);
        n = parse_all(&p, v->frame, v->len, got, 2);
        CHECK(n == 1, "%s: %zu messages decoded (last result %s)", v->name, n, rcvl_result_name(p.last_result));
        CHECK(n == 1 && msg_equal(&got[0], &v->msg), "%s: decoded fields differ", v->name);
        CHECK(p.counters.frames_ok == 1 && p.counters.frames_bad == 0, "%s: counters", v->name);
        /* message -> bytes */
        memset(frame, 0xAA, sizeof frame);
        len = rcvl_encode(&v->msg, frame);
        CHECK(len == v->len && memcmp(frame, v->frame, len) == 0, "%s: encoded %zu bytes differ from the vector", v->name,
              len);
        CHECK(len <= RCVL_MAX_FRAME, "%s: frame of %zu bytes", v->name, len);
    }
}

/* The frozen protocol version 1 and 2 frames (vectors/v1_messages.json, v2_messages.json): every one
 * refused as bad_version (a version 2 POSE, 63 encoded bytes, fits the length limit: its version decides). */
static void test_old_frames(void) {
    size_t i;
    CHECK(VEC_PROTOCOL_VERSION == RCVL_VERSION && RCVL_VERSION == 3u, "header speaks %u, vectors %u",
          (unsigned)RCVL_VERSION, (unsigned)VEC_PROTOCOL_VERSION);
    CHECK(VEC_V1_PROTOCOL_VERSION == 1u && VEC_V2_PROTOCOL_VERSION == 2u, "old vectors of versions %u, %u",
          (unsigned)VEC_V1_PROTOCOL_VERSION, (unsigned)VEC_V2_PROTOCOL_VERSION);
    CHECK(VEC_COUNT(VEC_OLD_FRAMES) > 0, "no old-version vectors");
    for (i = 0; i < VEC_COUNT(VEC_OLD_FRAMES); i++) {
        const vec_rejected_t *v = &VEC_OLD_FRAMES[i];
        rcvl_parser_t p;
        rcvl_message_t got[1];
        size_t n;
        rcvl_parser_init(&p);
        n = parse_all(&p, v->frame, v->len, got, 1);
        CHECK(n == 0 && p.counters.frames_bad == 1 && p.counters.bad[RCVL_BAD_VERSION] == 1 &&
                  p.last_result == RCVL_BAD_VERSION,
              "%s: %zu decoded, last result %s", v->name, n, rcvl_result_name(p.last_result));
    }
}

/* Every version byte but RCVL_VERSION: a CRC-correct PING is counted in bad_version and not delivered;
 * the same PING with the right version after it decodes. */
static void test_every_other_version(void) {
    unsigned ver;
    for (ver = 0; ver < 256; ver++) {
        uint8_t body[16], stream[2 * RCVL_MAX_FRAME];
        rcvl_parser_t p;
        rcvl_message_t got[2];
        size_t n, len = 0;
        int k;
        for (k = 0; k < 2; k++) {
            body[0] = (uint8_t)(k == 0 ? ver : RCVL_VERSION);
            body[1] = RCVL_PING;
            rcvl_wr16(body + 2, (uint16_t)(ver + 256u * (unsigned)k));
            rcvl_wr32(body + 4, 1000u + ver);
            rcvl_wr32(body + 8, 0xC0FFEE00u + ver);
            rcvl_wr32(body + 12, rcvl_crc32c(body, 12));
            len += rcvl_frame(body, 16, stream + len);
        }
        rcvl_parser_init(&p);
        n = parse_all(&p, stream, len, got, 2);
        if (ver == RCVL_VERSION) {
            CHECK(n == 2 && p.counters.frames_bad == 0, "version %u: %zu decoded", ver, n);
        } else {
            CHECK(n == 1 && got[0].seq == ver + 256u && got[0].version == RCVL_VERSION, "version %u: %zu decoded", ver,
                  n);
            CHECK(p.counters.frames_bad == 1 && p.counters.bad[RCVL_BAD_VERSION] == 1, "version %u: counted as %s", ver,
                  rcvl_result_name(p.last_result));
        }
    }
}

static void test_rejected(void) {
    size_t i;
    for (i = 0; i < VEC_COUNT(VEC_REJECTED); i++) {
        const vec_rejected_t *v = &VEC_REJECTED[i];
        rcvl_parser_t p;
        rcvl_message_t got[1];
        size_t n;
        rcvl_parser_init(&p);
        n = parse_all(&p, v->frame, v->len, got, 1);
        CHECK(n == 0, "%s: accepted", v->name);
        CHECK(p.counters.frames_bad == 1 && p.counters.bad[v->reason] == 1, "%s: expected %s, got %s", v->name,
              rcvl_result_name(v->reason), rcvl_result_name(p.last_result));
    }
}

static void test_streams(void) {
    size_t i, j;
    for (i = 0; i < VEC_COUNT(VEC_STREAMS); i++) {
        const vec_stream_t *v = &VEC_STREAMS[i];
        rcvl_parser_t p;
        rcvl_message_t got[16];
        size_t n;
        int r;
        rcvl_parser_init(&p);
        n = parse_all(&p, v->data, v->len, got, 16);
        CHECK(n == v->nseqs, "%s: %zu messages, expected %zu", v->name, n, v->nseqs);
        for (j = 0; j < n && j < v->nseqs && j < 16; j++) {
            CHECK(got[j].seq == v->seqs[j], "%s: message %zu has seq %u, expected %u", v->name, j, got[j].seq,
                  v->seqs[j]);
            CHECK(msg_equal(&got[j], &v->msgs[j]), "%s: message %zu: decoded fields differ", v->name, j);
        }
        CHECK(p.counters.frames_ok == v->frames_ok && p.counters.frames_bad == v->frames_bad, "%s: ok %u bad %u",
              v->name, (unsigned)p.counters.frames_ok, (unsigned)p.counters.frames_bad);
        for (r = 1; r < RCVL_NUM_RESULTS; r++)
            CHECK(p.counters.bad[r] == v->bad[r], "%s: %s = %u, expected %u", v->name,
                  rcvl_result_name((rcvl_result_t)r), (unsigned)p.counters.bad[r], (unsigned)v->bad[r]);
        CHECK(p.counters.bytes == v->len, "%s: byte counter", v->name);
    }
}

/* Every single-bit flip and every single-byte deletion of every vector frame
 * is refused, and the next intact frame still decodes (resync). */
static void test_single_damage(void) {
    size_t i, pos;
    int bit;
    for (i = 0; i < VEC_COUNT(VEC_MESSAGES); i++) {
        const vec_message_t *v = &VEC_MESSAGES[i];
        uint8_t buf[2 * RCVL_MAX_FRAME];
        rcvl_message_t got[4];
        for (pos = 1; pos + 1 < v->len; pos++) {
            for (bit = 0; bit < 8; bit++) {
                rcvl_parser_t p;
                size_t n;
                memcpy(buf, v->frame, v->len);
                buf[pos] ^= (uint8_t)(1u << bit);
                memcpy(buf + v->len, v->frame, v->len);
                rcvl_parser_init(&p);
                n = parse_all(&p, buf, 2 * v->len, got, 4);
                CHECK(n == 1 && msg_equal(&got[0], &v->msg), "%s: flip byte %zu bit %d: %zu decoded", v->name, pos,
                      bit, n);
            }
            {
                rcvl_parser_t p;
                size_t n;
                memcpy(buf, v->frame, pos);
                memcpy(buf + pos, v->frame + pos + 1, v->len - pos - 1);
                memcpy(buf + v->len - 1, v->frame, v->len);
                rcvl_parser_init(&p);
                n = parse_all(&p, buf, 2 * v->len - 1, got, 4);
                CHECK(n == 1 && msg_equal(&got[0], &v->msg), "%s: delete byte %zu: %zu decoded", v->name, pos, n);
            }
        }
    }
}

static void test_encoders(void) {
    uint8_t frame[RCVL_MAX_FRAME];
    uint16_t ids[RCVL_MAX_SELECTED + 1];
    rcvl_parser_t p;
    rcvl_message_t got[1], m;
    size_t len, k;
    for (k = 0; k <= RCVL_MAX_SELECTED; k++) ids[k] = (uint16_t)(1000 + k);

    len = rcvl_encode_ping(7, 8, 0x01020304u, frame);
    rcvl_parser_init(&p);
    CHECK(len > 0 && parse_all(&p, frame, len, got, 1) == 1 && got[0].type == RCVL_PING &&
              got[0].u.ping.nonce == 0x01020304u && got[0].seq == 7 && got[0].timestamp_us == 8,
          "ping round trip");

    len = rcvl_encode_set_rate(9, 10, 12.5f, frame);
    rcvl_parser_init(&p);
    CHECK(len > 0 && parse_all(&p, frame, len, got, 1) == 1 && got[0].type == RCVL_SET_RATE &&
              got[0].u.set_rate.rate_hz == 12.5f,
          "set_rate round trip");
    CHECK(rcvl_encode_set_rate(0, 0, -1.0f, frame) == 0, "negative rate refused");
    CHECK(rcvl_encode_set_rate(0, 0, (float)NAN, frame) == 0, "NaN rate refused");
    CHECK(rcvl_encode_set_rate(0, 0, (float)INFINITY, frame) == 0, "inf rate refused");

    len = rcvl_encode_select_objects(11, 12, ids, RCVL_MAX_SELECTED, frame);
    rcvl_parser_init(&p);
    CHECK(len == 3 + RCVL_HEADER_SIZE + 1 + 2 * RCVL_MAX_SELECTED + RCVL_CRC_SIZE &&
              parse_all(&p, frame, len, got, 1) == 1 &&
              got[0].u.select_objects.count == RCVL_MAX_SELECTED &&
              got[0].u.select_objects.obj_ids[RCVL_MAX_SELECTED - 1] == 1000 + RCVL_MAX_SELECTED - 1,
          "select_objects round trip, %zu bytes", len);
    CHECK(rcvl_encode_select_objects(0, 0, ids, RCVL_MAX_SELECTED + 1, frame) == 0, "25 objects refused");

    memset(&m, 0, sizeof m);
    m.type = 0x7F;
    CHECK(rcvl_encode(&m, frame) == 0, "unknown type refused");
    m.type = RCVL_POSE;
    CHECK(rcvl_encode(&m, frame) == 0, "zero quaternion refused");
    m.u.pose.q[0] = 1.0f;
    m.u.pose.status = 4;
    CHECK(rcvl_encode(&m, frame) == 0, "unknown status refused");
    m.u.pose.status = RCVL_OBJ_OK;
    CHECK(rcvl_encode(&m, frame) == RCVL_MAX_FRAME, "a POSE frame is exactly %u bytes", RCVL_MAX_FRAME);
    m.u.pose.frame = RCVL_FRAME_LAST + 1;
    CHECK(rcvl_encode(&m, frame) == 0, "unknown frame refused");
    m.u.pose.frame = 255;
    CHECK(rcvl_encode(&m, frame) == 0, "frame 255 refused");
    for (k = RCVL_FRAME_CAMERA; k <= RCVL_FRAME_LAST; k++) {
        m.u.pose.frame = (uint8_t)k;
        len = rcvl_encode(&m, frame);
        rcvl_parser_init(&p);
        CHECK(len == RCVL_MAX_FRAME && parse_all(&p, frame, len, got, 1) == 1 && got[0].type == RCVL_POSE &&
                  got[0].u.pose.frame == k && got[0].version == RCVL_VERSION,
              "pose in frame %zu round trip", k);
    }
    m.u.pose.instance = RCVL_INSTANCE_MAX + 1;
    CHECK(rcvl_encode(&m, frame) == 0, "pose instance 255 refused");
    memset(&m, 0, sizeof m);
    m.type = RCVL_STATUS;
    m.u.status.instance = RCVL_INSTANCE_MAX + 1;
    CHECK(rcvl_encode(&m, frame) == 0, "status instance 255 refused");
    m.u.status.instance = RCVL_INSTANCE_MAX;
    len = rcvl_encode(&m, frame);
    rcvl_parser_init(&p);
    CHECK(len == 3 + RCVL_HEADER_SIZE + 18 + RCVL_CRC_SIZE && parse_all(&p, frame, len, got, 1) == 1 &&
              got[0].type == RCVL_STATUS && got[0].u.status.instance == RCVL_INSTANCE_MAX,
          "status instance %u round trip, %zu bytes", RCVL_INSTANCE_MAX, len);
}

/* Every instance number 0..RCVL_INSTANCE_MAX of one object in one camera frame, back to back:
 * each decodes once, in order, with its own t; then a CRC-correct instance 255 is refused as
 * bad_value and the stream goes on. */
static void test_instances_of_one_object(void) {
    static uint8_t stream[(RCVL_INSTANCE_MAX + 3) * RCVL_MAX_FRAME];
    static rcvl_message_t got[RCVL_INSTANCE_MAX + 3];
    rcvl_message_t m;
    rcvl_parser_t p;
    uint8_t body[RCVL_MAX_BODY];
    size_t len = 0, n, k;
    memset(&m, 0, sizeof m);
    m.type = RCVL_POSE;
    m.u.pose.obj_id = 5;
    m.u.pose.frame_seq = 2000;
    m.u.pose.q[0] = 1.0f;
    m.u.pose.frame = RCVL_FRAME_BASE;
    for (k = 0; k <= RCVL_INSTANCE_MAX; k++) {
        m.seq = (uint16_t)k;
        m.u.pose.instance = (uint8_t)k;
        m.u.pose.t[0] = 0.01f * (float)k;
        len += rcvl_encode(&m, stream + len);
    }
    /* instance 255: rcvl_encode refuses it, so the body is built by hand (identity pose, correct CRC) */
    memset(body, 0, sizeof body);
    body[0] = RCVL_VERSION;
    body[1] = RCVL_POSE;
    rcvl_wr16(body + 2, 999);
    rcvl_wr16(body + RCVL_HEADER_SIZE, 5);
    rcvl_wrf(body + RCVL_HEADER_SIZE + 33, 1.0f);
    body[RCVL_HEADER_SIZE + 50] = RCVL_INSTANCE_MAX + 1;
    rcvl_wr32(body + RCVL_HEADER_SIZE + 51, rcvl_crc32c(body, RCVL_HEADER_SIZE + 51));
    len += rcvl_frame(body, RCVL_MAX_BODY, stream + len);
    m.seq = 1000;
    m.u.pose.instance = 7;
    len += rcvl_encode(&m, stream + len);
    rcvl_parser_init(&p);
    n = parse_all(&p, stream, len, got, RCVL_INSTANCE_MAX + 3);
    CHECK(n == RCVL_INSTANCE_MAX + 2, "%zu of %u poses decoded", n, RCVL_INSTANCE_MAX + 2);
    for (k = 0; k <= RCVL_INSTANCE_MAX && k < n; k++)
        CHECK(got[k].u.pose.obj_id == 5 && got[k].u.pose.frame_seq == 2000 && got[k].u.pose.instance == k &&
                  feq(got[k].u.pose.t[0], 0.01f * (float)k),
              "instance %zu decoded as %u", k, (unsigned)got[k].u.pose.instance);
    CHECK(n == RCVL_INSTANCE_MAX + 2 && got[n - 1].seq == 1000 && got[n - 1].u.pose.instance == 7,
          "the pose after instance 255");
    CHECK(p.counters.frames_bad == 1 && p.counters.bad[RCVL_BAD_VALUE] == 1, "instance 255 counted as %s",
          rcvl_result_name(p.last_result));
}

/* |q|^2 at the tolerance edge: the parser and rcvl_quat_norm_ok decide as the vector says. */
static void test_quat_edge(void) {
    size_t i;
    CHECK(feq(RCVL_QUAT_NORM2_TOL, VEC_QUAT_NORM2_TOL), "header and vectors disagree on the tolerance");
    for (i = 0; i < VEC_COUNT(VEC_QUAT_EDGE); i++) {
        const vec_quat_edge_t *v = &VEC_QUAT_EDGE[i];
        rcvl_parser_t p;
        rcvl_message_t got[1];
        size_t n;
        rcvl_parser_init(&p);
        n = parse_all(&p, v->frame, v->len, got, 1);
        CHECK(rcvl_quat_norm_ok(v->q) == v->accepted, "%s: rcvl_quat_norm_ok says %d", v->name, !v->accepted);
        CHECK(n == (size_t)v->accepted, "%s: %zu decoded (last result %s)", v->name, n,
              rcvl_result_name(p.last_result));
        CHECK(v->accepted || p.counters.bad[RCVL_BAD_VALUE] == 1, "%s: refused as %s, expected bad_value", v->name,
              rcvl_result_name(p.last_result));
        CHECK(!v->accepted || (n == 1 && memcmp(got[0].u.pose.q, v->q, sizeof v->q) == 0), "%s: q differs", v->name);
    }
}

/* Long runs without a delimiter stay bounded and count once. */
static void test_overflow(void) {
    rcvl_parser_t p;
    rcvl_message_t m;
    size_t i;
    uint8_t frame[RCVL_MAX_FRAME];
    size_t len = rcvl_encode_ping(1, 2, 3, frame);
    rcvl_parser_init(&p);
    for (i = 0; i < 100000; i++) CHECK(!rcvl_parse_byte(&p, (uint8_t)(1 + i % 255), &m), "garbage accepted");
    CHECK(p.counters.frames_bad == 0, "counted before the delimiter");
    CHECK(parse_all(&p, frame, len, &m, 1) == 1, "frame after 100000 garbage bytes lost");
    CHECK(p.counters.bad[RCVL_BAD_TOO_LONG] == 1 && p.counters.frames_bad == 1, "too long counted once");
}

int main(void) {
    test_crc();
    test_messages();
    test_rejected();
    test_old_frames();
    test_every_other_version();
    test_streams();
    test_single_damage();
    test_encoders();
    test_instances_of_one_object();
    test_quat_edge();
    test_overflow();
    if (g_failures) {
        printf("FAILED %d of %d checks\n", g_failures, g_checks);
        return 1;
    }
    printf("ok %d checks (%zu message, %zu rejected, %zu stream, %zu quat_edge, %zu v1/v2 vectors)\n", g_checks,
           VEC_COUNT(VEC_MESSAGES), VEC_COUNT(VEC_REJECTED), VEC_COUNT(VEC_STREAMS), VEC_COUNT(VEC_QUAT_EDGE),
           VEC_COUNT(VEC_OLD_FRAMES));
    return 0;
}
