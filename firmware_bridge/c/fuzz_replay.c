/*
 * fuzz_replay - runs the libFuzzer target (fuzz_parser.c) without libFuzzer,
 * so any C compiler (gcc + ASan/UBSan in `make check`) exercises its checks.
 *
 *   fuzz_replay [-m N] FILE...
 *
 * Each FILE (e.g. the corpus from gen_vectors.py --corpus) goes through
 * LLVMFuzzerTestOneInput as is, then N deterministic mutations of it (a
 * 64-bit LCG seeded by the file's index: bit flips, random bytes, inserted,
 * deleted and duplicated runs, the mode byte changed). The target abort()s on
 * a broken invariant and the sanitizers report memory errors; otherwise it
 * prints "fuzz_replay: ok <inputs> inputs" and exits 0 (1 on an unreadable
 * file, 2 on bad usage).
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

#define MAX_INPUT 4096

static uint64_t g_state;

static uint32_t rnd(uint32_t n) { /* uniform enough in [0, n) for n > 0 */
    g_state = g_state * 6364136223846793005ull + 1442695040888963407ull;
    return (uint32_t)((g_state >> 33) % n);
}

static size_t mutate(uint8_t *buf, size_t len) {
    int edits = 1 + (int)rnd(4), e;
    for (e = 0; e < edits; e++) {
        size_t pos = len ? rnd((uint32_t)len) : 0, k, n;
        switch (rnd(6)) {
        case 0: /* flip a bit */
            if (len) buf[pos] ^= (uint8_t)(1u << rnd(8));
            break;
        case 1: /* set a byte (0x00 often: a delimiter) */
            if (len) buf[pos] = rnd(4) == 0 ? 0 : (uint8_t)rnd(256);
            break;
        case 2: /* insert a few random bytes */
            n = 1 + rnd(4);
            if (len + n > MAX_INPUT) break;
            memmove(buf + pos + n, buf + pos, len - pos);
            for (k = 0; k < n; k++) buf[pos + k] = (uint8_t)rnd(256);
            len += n;
            break;
        case 3: /* delete a run */
            n = 1 + rnd(8);
            if (pos + n > len) n = len - pos;
            memmove(buf + pos, buf + pos + n, len - pos - n);
            len -= n;
            break;
        case 4: /* duplicate a run (e.g. a frame twice) */
            n = 1 + rnd(70);
            if (pos + n > len) n = len - pos;
            if (len + n > MAX_INPUT) break;
            memmove(buf + pos + 2 * n, buf + pos + n, len - pos - n);
            memcpy(buf + pos + n, buf + pos, n);
            len += n;
            break;
        default: /* another mode */
            if (len) buf[0] = (uint8_t)rnd(4);
            break;
        }
    }
    return len;
}

int main(int argc, char **argv) {
    static uint8_t seed[MAX_INPUT], buf[MAX_INPUT];
    long mutations = 0;
    unsigned long inputs = 0;
    int i, first = 1;
    if (argc >= 3 && strcmp(argv[1], "-m") == 0) {
        char *end = NULL;
        mutations = strtol(argv[2], &end, 10);
        if (*end || mutations < 0) {
            fprintf(stderr, "usage: fuzz_replay [-m N] FILE...\n");
            return 2;
        }
        first = 3;
    }
    for (i = first; i < argc; i++) {
        FILE *f = fopen(argv[i], "rb");
        size_t len;
        long k;
        if (f == NULL) {
            fprintf(stderr, "fuzz_replay: cannot open %s\n", argv[i]);
            return 1;
        }
        len = fread(seed, 1, sizeof seed, f);
        fclose(f);
        LLVMFuzzerTestOneInput(seed, len);
        inputs++;
        g_state = 0x9E3779B97F4A7C15ull * (uint64_t)(i + 1);
        for (k = 0; k < mutations; k++) {
            size_t n;
            memcpy(buf, seed, len);
            n = mutate(buf, len);
            LLVMFuzzerTestOneInput(buf, n);
            inputs++;
        }
    }
    printf("fuzz_replay: ok %lu inputs\n", inputs);
    return 0;
}
