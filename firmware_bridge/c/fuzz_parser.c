/*
 * libFuzzer target for rcvlink.h (clang -fsanitize=fuzzer,address,undefined).
 * Input: arbitrary bytes fed to the parser one at a time. Every message it
 * accepts must pass the field rules, re-encode to at most RCVL_MAX_FRAME
 * bytes, and decode again to the same bytes; the counters must add up.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "rcvlink.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    rcvl_parser_t p, p2;
    rcvl_message_t m, m2;
    uint8_t frame[RCVL_MAX_FRAME], frame2[RCVL_MAX_FRAME];
    size_t i, j, len, len2, found;
    uint32_t frames = 0;
    rcvl_parser_init(&p);
    for (i = 0; i < size; i++) {
        if (!rcvl_parse_byte(&p, data[i], &m)) continue;
        frames++;
        if (rcvl_check_values(&m) != RCVL_OK) abort();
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
    return 0;
}
