/*
 * pose_decoder - the controller simulator: protocol bytes in, JSON lines out.
 *
 *   pose_decoder [--max-frames N] [--idle-exit SECONDS] [--baud B] [PATH | -]
 *
 * Reads stdin, or PATH (a tty is set raw at --baud, default 115200), and
 * prints one JSON line per decoded message, with the field names of
 * PROTOCOL.md plus "type", "seq" and "timestamp_us" (a POSE's "frame": 0
 * camera, 1 robot base; POSE and STATUS "instance"). It stops at end of
 * input (EOF, or EIO when the other end of a pty closes), on SIGINT/SIGTERM,
 * after N decoded messages, or after SECONDS without a byte, and then prints
 * {"type":"COUNTERS",...} and exits 0 (1 on a read error, 2 on bad usage).
 */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <fcntl.h>
#include <inttypes.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <unistd.h>

#include "rcvlink.h"

static volatile sig_atomic_t g_stop = 0;

static void on_signal(int sig) {
    (void)sig;
    g_stop = 1;
}

static void usage(void) {
    fprintf(stderr, "usage: pose_decoder [--max-frames N] [--idle-exit SECONDS] [--baud B] [PATH | -]\n");
}

static speed_t baud_constant(long baud) {
    switch (baud) {
    case 9600: return B9600;
    case 19200: return B19200;
    case 38400: return B38400;
    case 57600: return B57600;
    case 115200: return B115200;
    case 230400: return B230400;
    default: return B0;
    }
}

static int set_raw(int fd, long baud) {
    struct termios tio;
    speed_t sp = baud_constant(baud);
    if (tcgetattr(fd, &tio) != 0) return -1;
    tio.c_iflag &= ~(tcflag_t)(IGNBRK | BRKINT | PARMRK | ISTRIP | INLCR | IGNCR | ICRNL | IXON | IXOFF);
    tio.c_oflag &= ~(tcflag_t)OPOST;
    tio.c_lflag &= ~(tcflag_t)(ECHO | ECHONL | ICANON | ISIG | IEXTEN);
    tio.c_cflag &= ~(tcflag_t)(CSIZE | PARENB | CSTOPB);
    tio.c_cflag |= CS8 | CREAD | CLOCAL;
    tio.c_cc[VMIN] = 1;
    tio.c_cc[VTIME] = 0;
    if (sp != B0) {
        cfsetispeed(&tio, sp);
        cfsetospeed(&tio, sp);
    }
    return tcsetattr(fd, TCSANOW, &tio);
}

static void print_floats(const float *v, int n) {
    int i;
    putchar('[');
    for (i = 0; i < n; i++) printf(i ? ",%.9g" : "%.9g", (double)v[i]);
    putchar(']');
}

static void print_message(const rcvl_message_t *m) {
    int i;
    switch (m->type) {
    case RCVL_POSE: {
        const rcvl_pose_t *p = &m->u.pose;
        printf("{\"type\":\"POSE\",\"obj_id\":%u,\"status\":%u,\"confidence\":%.17g,\"frame_seq\":%" PRIu32
               ",\"capture_ts_us\":%" PRIu64 ",\"latency_us\":%" PRIu32 ",\"t\":",
               (unsigned)p->obj_id, (unsigned)p->status, p->confidence_q16 / 65535.0, p->frame_seq,
               p->capture_ts_us, p->latency_us);
        print_floats(p->t, 3);
        fputs(",\"q\":", stdout);
        print_floats(p->q, 4);
        printf(",\"frame\":%u,\"instance\":%u", (unsigned)p->frame, (unsigned)p->instance);
        break;
    }
    case RCVL_STATUS: {
        const rcvl_status_t *s = &m->u.status;
        printf("{\"type\":\"STATUS\",\"obj_id\":%u,\"status\":%u,\"confidence\":%.17g,\"frame_seq\":%" PRIu32
               ",\"capture_ts_us\":%" PRIu64 ",\"instance\":%u",
               (unsigned)s->obj_id, (unsigned)s->status, s->confidence_q16 / 65535.0, s->frame_seq,
               s->capture_ts_us, (unsigned)s->instance);
        break;
    }
    case RCVL_HEARTBEAT: {
        const rcvl_heartbeat_t *h = &m->u.heartbeat;
        printf("{\"type\":\"HEARTBEAT\",\"state\":%u,\"error_flags\":%u,\"rate_limit_hz\":%.9g,"
               "\"pose_rate_hz\":%.9g,\"poses_dropped\":%" PRIu32,
               (unsigned)h->state, (unsigned)h->error_flags, (double)h->rate_limit_hz, (double)h->pose_rate_hz,
               h->poses_dropped);
        break;
    }
    case RCVL_PONG:
        printf("{\"type\":\"PONG\",\"nonce\":%" PRIu32 ",\"ping_timestamp_us\":%" PRIu32, m->u.pong.nonce,
               m->u.pong.ping_timestamp_us);
        break;
    case RCVL_PING:
        printf("{\"type\":\"PING\",\"nonce\":%" PRIu32, m->u.ping.nonce);
        break;
    case RCVL_SET_RATE:
        printf("{\"type\":\"SET_RATE\",\"rate_hz\":%.9g", (double)m->u.set_rate.rate_hz);
        break;
    case RCVL_SELECT_OBJECTS:
        fputs("{\"type\":\"SELECT_OBJECTS\",\"obj_ids\":[", stdout);
        for (i = 0; i < m->u.select_objects.count; i++)
            printf(i ? ",%u" : "%u", (unsigned)m->u.select_objects.obj_ids[i]);
        putchar(']');
        break;
    default:
        return; /* the parser delivers known types only */
    }
    printf(",\"seq\":%u,\"timestamp_us\":%" PRIu32 "}\n", (unsigned)m->seq, m->timestamp_us);
}

static void print_counters(const rcvl_counters_t *c, const char *reason) {
    int r;
    printf("{\"type\":\"COUNTERS\",\"bytes\":%" PRIu32 ",\"frames_ok\":%" PRIu32 ",\"frames_bad\":%" PRIu32, c->bytes,
           c->frames_ok, c->frames_bad);
    for (r = 1; r < RCVL_NUM_RESULTS; r++) printf(",\"%s\":%" PRIu32, rcvl_result_name((rcvl_result_t)r), c->bad[r]);
    printf(",\"exit\":\"%s\"}\n", reason);
    fflush(stdout);
}

int main(int argc, char **argv) {
    const char *path = NULL;
    long max_frames = -1, baud = 115200;
    double idle_exit = -1.0;
    int fd = STDIN_FILENO, i, rc = 0;
    const char *reason = "eof";
    struct sigaction sa;
    rcvl_parser_t parser;
    rcvl_message_t msg;
    uint8_t buf[512];

    for (i = 1; i < argc; i++) {
        char *end = NULL;
        if (strcmp(argv[i], "--max-frames") == 0 && i + 1 < argc) {
            max_frames = strtol(argv[++i], &end, 10);
            if (*end || max_frames < 0) return usage(), 2;
        } else if (strcmp(argv[i], "--idle-exit") == 0 && i + 1 < argc) {
            idle_exit = strtod(argv[++i], &end);
            if (*end || !(idle_exit >= 0)) return usage(), 2;
        } else if (strcmp(argv[i], "--baud") == 0 && i + 1 < argc) {
            baud = strtol(argv[++i], &end, 10);
            if (*end || baud_constant(baud) == B0) {
                fprintf(stderr, "pose_decoder: unsupported baud rate %s\n", argv[i]);
                return 2;
            }
        } else if (strcmp(argv[i], "-h") == 0 || strcmp(argv[i], "--help") == 0) {
            usage();
            return 0;
        } else if (argv[i][0] == '-' && argv[i][1] != '\0') {
            usage();
            return 2;
        } else if (path == NULL) {
            path = argv[i];
        } else {
            usage();
            return 2;
        }
    }

    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal; /* no SA_RESTART: read/poll return EINTR */
    sigemptyset(&sa.sa_mask);
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    setvbuf(stdout, NULL, _IOLBF, 0);

    if (path != NULL && strcmp(path, "-") != 0) {
        fd = open(path, O_RDONLY | O_NOCTTY);
        if (fd < 0) {
            fprintf(stderr, "pose_decoder: cannot open %s: %s\n", path, strerror(errno));
            return 1;
        }
    }
    if (isatty(fd) && set_raw(fd, baud) != 0) {
        fprintf(stderr, "pose_decoder: cannot set %s raw: %s\n", path ? path : "stdin", strerror(errno));
        return 1;
    }

    rcvl_parser_init(&parser);
    while (!g_stop) {
        ssize_t n, k;
        if (idle_exit >= 0) {
            struct pollfd pfd;
            int pr;
            pfd.fd = fd;
            pfd.events = POLLIN;
            pfd.revents = 0;
            pr = poll(&pfd, 1, (int)(idle_exit * 1000.0));
            if (pr == 0) {
                reason = "idle";
                break;
            }
            if (pr < 0) {
                if (errno == EINTR) continue;
                reason = "error";
                rc = 1;
                break;
            }
        }
        n = read(fd, buf, sizeof buf);
        if (n == 0) break; /* EOF */
        if (n < 0) {
            if (errno == EINTR || errno == EAGAIN) continue;
            if (errno == EIO) break; /* the pty's other end closed */
            fprintf(stderr, "pose_decoder: read: %s\n", strerror(errno));
            reason = "error";
            rc = 1;
            break;
        }
        for (k = 0; k < n; k++) {
            if (rcvl_parse_byte(&parser, buf[k], &msg)) {
                print_message(&msg);
                if (max_frames >= 0 && (long)parser.counters.frames_ok >= max_frames) {
                    reason = "max_frames";
                    g_stop = 2;
                    break;
                }
            }
        }
    }
    if (g_stop == 1) reason = "signal";
    print_counters(&parser.counters, reason);
    if (fd != STDIN_FILENO) close(fd);
    return rc;
}
