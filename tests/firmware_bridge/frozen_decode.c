/*
 * frozen_decode: a frozen older parser (v1/rcvlink_v1.h or v2/rcvlink_v2.h, chosen at build time with
 * -DFROZEN_HEADER='"rcvlink_vN.h"' -I vN) on stdin, one line per non-empty frame: "ok <type> <seq>" or
 * the counter it was refused into ("bad_version", "bad_too_long", ...); then "counters frames_ok frames_bad".
 * Built and run by tests/firmware_bridge/test_versions.py.
 */
#include <stdio.h>

#include FROZEN_HEADER

int main(void) {
    rcvl_parser_t p;
    rcvl_message_t m;
    int c;
    uint32_t seen = 0;
    rcvl_parser_init(&p);
    while ((c = getchar()) != EOF) {
        if (rcvl_parse_byte(&p, (uint8_t)c, &m))
            printf("ok %u %u\n", (unsigned)m.type, (unsigned)m.seq);
        else if (p.counters.frames_bad != seen)
            printf("%s\n", rcvl_result_name(p.last_result));
        seen = p.counters.frames_bad;
    }
    printf("counters %u %u\n", (unsigned)p.counters.frames_ok, (unsigned)p.counters.frames_bad);
    return 0;
}
