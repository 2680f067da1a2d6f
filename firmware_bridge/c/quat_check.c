/*
 * quat_check - rcvl_quat_norm_ok() on raw quaternions, to compare with the Python rule.
 *
 *   quat_check < quats.bin > verdicts.bin
 *
 * stdin: quaternions (w, x, y, z), 4 little-endian binary32 each (16 bytes);
 * stdout: one byte per quaternion, 1 accepted, 0 refused. Exit 0, or 1 when
 * the input ends inside a quaternion or a read/write fails.
 */
#include <stdio.h>

#include "rcvlink.h"

int main(void) {
    uint8_t b[16];
    float q[4];
    size_t n;
    int k;
    while ((n = fread(b, 1, sizeof b, stdin)) == sizeof b) {
        for (k = 0; k < 4; k++) q[k] = rcvl_rdf(b + 4 * k);
        putchar(rcvl_quat_norm_ok(q) ? 1 : 0);
    }
    if (n != 0 || ferror(stdin)) {
        fprintf(stderr, "quat_check: input ends %zu bytes into a 16-byte quaternion\n", n);
        return 1;
    }
    return fflush(stdout) == 0 ? 0 : 1;
}
