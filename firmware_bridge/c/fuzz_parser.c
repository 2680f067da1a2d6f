/*
 * libFuzzer target for rcvlink.h (clang -fsanitize=fuzzer,address,undefined;
 * `make fuzz`). Without clang, fuzz_replay.c runs it on files and on
 * deterministic mutations of them (any C compiler; `make check` does).
 * Input: data[0] picks the mode. Bit 0 clear: the rest is raw line bytes.
 * Bit 0 set: the rest is cut into chunks (a length byte, then header+payload
 * bytes) that get a correct CRC and COBS framing, so the fuzzer reaches the
 * checks behind the CRC (version, type, length, values); with bit 1 set too,
 * each chunk's first byte is forced to RCVL_VERSION, so it gets past the
 * version check to the type, length and value checks (POSE.frame and
 * POSE/STATUS.instance included). gen_vectors.py --corpus seeds both modes:
 * every vector as raw bytes (mode 0) and its frames' bodies as chunks (mode 1).
 * Either way every message the parser accepts must be of RCVL_VERSION, pass
 * the field rules (a POSE's frame a known enum rcvl_frame, an instance of a
 * POSE or STATUS at most RCVL_INSTANCE_MAX), re-encode to at most
 * RCVL_MAX_FRAME bytes and decode again to the same bytes, and the counters
 * must add up.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "rcvlink.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

/* Odd mode: build CRC-correct frames from the input; returns the stream length. */
static size_t make_frames(const uint8_t *data, size_t size, uint8_t *out, size_t cap, int force_version) {
    size_t i = 0, o = 0;
    uint8_t body[RCVL_MAX_BODY + 8];
    while (i < size && o + RCVL_MAX_FRAME + 16 <= cap) {
        size_t n = data[i++] % (RCVL_MAX_BODY - RCVL_CRC_SIZE + 4); /* up to 3 bytes too long */
        if (n > size - i) n = size - i;
        memcpy(body, data + i, n);
        i += n;
        if (force_version && n > 0) body[0] = (uint8_t)RCVL_VERSION;
        rcvl_wr32(body + n, rcvl_crc32c(body, n));
        o += rcvl_frame(body, n + RCVL_CRC_SIZE, out + o);
    }
    return o;
}

static void check_stream(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    static uint8_t framed[1 << 16];
    if (size == 0) return 0;
    if (data[0] & 1)
        check_stream(framed, make_frames(data + 1, size - 1, framed, sizeof framed, (data[0] & 2) != 0));
    else
        check_stream(data + 1, size - 1);
    return 0;
}

static void check_stream(const uint8_t *data, size_t size) {
    rcvl_parser_t p, p2;
    rcvl_message_t m, m2;
    uint8_t frame[RCVL_MAX_FRAME], frame2[RCVL_MAX_FRAME];
    size_t i, j, len, len2, found;
    uint32_t frames = 0;
    rcvl_parser_init(&p);
    for (i = 0; i < size; i++) {
        if (!rcvl_parse_byte(&p, data[i], &m)) continue;
        frames++;
        if (m.version != RCVL_VERSION) abort(); /* another version is never delivered */
        if (rcvl_check_values(&m) != RCVL_OK) abort();
        if (m.type == RCVL_POSE && m.u.pose.frame > RCVL_FRAME_LAST) abort();
        if (m.type == RCVL_POSE && m.u.pose.instance > RCVL_INSTANCE_MAX) abort();
        if (m.type == RCVL_STATUS && m.u.status.instance > RCVL_INSTANCE_MAX) abort();
        len = rcvl_encode(&m, frame);
        if (len == 0 || len > RCVL_MAX_FRAME) abort();
        rcvl_parser_init(&p2);
        found = 0;
        for (j = 0; j < len; j++)
            if (rcvl_parse_byte(&p2, frame[j], &m2)) found++;
        if (found != 1) abort();
        len2 = rcvl_encode(&m2, frame2);
        if (len2 != len || memcmp(frame, frame2, len) != 0) abort();
    }
    if (p.counters.frames_ok != frames || p.counters.bytes != size) abort();
    {
        uint32_t sum = 0;
        int r;
        for (r = 1; r < RCVL_NUM_RESULTS; r++) sum += p.counters.bad[r];
        if (sum != p.counters.frames_bad || p.counters.bad[RCVL_OK] != 0) abort();
    }
    if (p.len > RCVL_MAX_BODY || p.encoded_len > RCVL_MAX_ENCODED) abort();
}
