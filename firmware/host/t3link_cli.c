/*
 * t3link_cli: the t3link library behind a line protocol on stdin/stdout, for the host
 * tests (test/test_firmware.py compares every answer with the Python codec).
 *
 * One request per line, one answer line per request; byte strings are hex ("-" is the
 * empty one), doubles are C99 hex floats (Python float.hex()), so no value is rounded on
 * the way.
 *
 *   crc HEX | cobs HEX | uncobs HEX | sha HEX | hmac KEY MSG
 *   fixed VALUE SCALE LIMIT                  -> CODE SATURATED
 *   pose X Y THETA V OMEGA                   -> X Y THETA V OMEGA SATURATED (codes)
 *   cmd KEY|- COUNTER SYNC V OMEGA STOP      -> wire hex (V, OMEGA in mm/s, mrad/s)
 *   tlm SEQ X Y THETA V OMEGA                -> wire hex
 *   status SEQ ACC CRC MAC REPLAYS AUTH GAPS WD -> wire hex
 *   link KEY|- AUTH LAST TIMEOUT_MS          -> ok | ERR
 *   feed NOW_MS HEX                          -> cmds=... stats=...
 *   drive NOW_MS                             -> DRIVING V OMEGA WATCHDOG_STOPS
 *   next X Y THETA V OMEGA                   -> wire hex of the link's next frame
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "t3link.h"

#define LINE_MAX_CHARS 20000
#define DATA_MAX (LINE_MAX_CHARS / 2)

static char line[LINE_MAX_CHARS];
static uint8_t data[DATA_MAX];
static uint8_t data2[DATA_MAX];
static t3_link link_state;

static int unhex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = strlen(s), i;
    if (!strcmp(s, "-")) return 0;      /* the empty byte string */
    if (n % 2 || n / 2 > cap) return -1;
    for (i = 0; i < n / 2; ++i) {
        unsigned value;
        if (sscanf(s + 2 * i, "%2x", &value) != 1) return -1;
        out[i] = (uint8_t)value;
    }
    return (int)(n / 2);
}

static void print_hex(const uint8_t *p, size_t n)
{
    size_t i;
    if (n == 0) printf("-");
    for (i = 0; i < n; ++i) printf("%02x", p[i]);
}

static double number(const char *s) { return strtod(s, NULL); }

static int pose_args(char **argv, t3_pose *pose)
{
    t3_pose_from_si(pose, number(argv[0]), number(argv[1]), number(argv[2]), number(argv[3]),
                    number(argv[4]));
    return 0;
}

static void print_stats(const t3_stats *s)
{
    printf(" stats=%lu,%lu,%lu,%lu,%lu,%lu,%lu,%lu,%lu,%lu,%lu,%lu,%lu",
           (unsigned long)s->bytes_in, (unsigned long)s->frames_ok,
           (unsigned long)s->crc_errors, (unsigned long)s->mac_errors,
           (unsigned long)s->auth_mismatch, (unsigned long)s->replays,
           (unsigned long)s->sequence_gaps, (unsigned long)s->frames_lost,
           (unsigned long)s->largest_gap, (unsigned long)s->malformed,
           (unsigned long)s->overruns, (unsigned long)s->resyncs, (unsigned long)s->foreign);
}

static int handle(int argc, char **argv)
{
    const char *op = argv[0];
    int n;
    if (!strcmp(op, "crc") && argc == 2) {
        if ((n = unhex(argv[1], data, DATA_MAX)) < 0) return -1;
        printf("%04x", t3_crc16(data, (size_t)n));
    } else if (!strcmp(op, "cobs") && argc == 2) {
        if ((n = unhex(argv[1], data, 254)) < 0) return -1;
        print_hex(data2, t3_cobs_encode(data, (size_t)n, data2));
    } else if (!strcmp(op, "uncobs") && argc == 2) {
        int m;
        if ((n = unhex(argv[1], data, DATA_MAX)) < 0) return -1;
        m = t3_cobs_decode(data, (size_t)n, data);
        if (m < 0) printf("ERR");
        else print_hex(data, (size_t)m);
    } else if (!strcmp(op, "sha") && argc == 2) {
        t3_sha256 ctx;
        uint8_t digest[T3_SHA256_DIGEST];
        if ((n = unhex(argv[1], data, DATA_MAX)) < 0) return -1;
        t3_sha256_init(&ctx);
        t3_sha256_update(&ctx, data, (size_t)n);
        t3_sha256_final(&ctx, digest);
        print_hex(digest, sizeof digest);
    } else if (!strcmp(op, "hmac") && argc == 3) {
        t3_hmac_key key;
        uint8_t mac[T3_SHA256_DIGEST];
        int k = unhex(argv[1], data2, DATA_MAX);
        if (k < 0 || (n = unhex(argv[2], data, DATA_MAX)) < 0) return -1;
        if (t3_hmac_init(&key, data2, (size_t)k) != 0) return -1;
        t3_hmac(&key, data, (size_t)n, mac);
        print_hex(mac, sizeof mac);
    } else if (!strcmp(op, "fixed") && argc == 4) {
        uint8_t sat;
        long code = t3_fixed(number(argv[1]), number(argv[2]), strtol(argv[3], NULL, 10), &sat);
        printf("%ld %u", code, sat);
    } else if (!strcmp(op, "pose") && argc == 6) {
        t3_pose pose;
        pose_args(argv + 1, &pose);
        printf("%d %d %d %d %d %u", pose.x, pose.y, pose.theta, pose.v, pose.omega,
               pose.saturated);
    } else if (!strcmp(op, "cmd") && argc == 7) {
        t3_hmac_key key;
        int k;
        if (strcmp(argv[1], "-")) {
            if ((k = unhex(argv[1], data2, DATA_MAX)) < 0) return -1;
            if (t3_hmac_init(&key, data2, (size_t)k) != 0) return -1;
        }
        print_hex(data, t3_encode_command((uint32_t)strtoul(argv[2], NULL, 10),
                                          (uint8_t)atoi(argv[3]), (int16_t)atoi(argv[4]),
                                          (int16_t)atoi(argv[5]), (uint8_t)atoi(argv[6]),
                                          strcmp(argv[1], "-") ? &key : NULL, data));
    } else if (!strcmp(op, "tlm") && argc == 7) {
        t3_pose pose;
        pose_args(argv + 2, &pose);
        print_hex(data, t3_encode_telemetry((uint8_t)strtoul(argv[1], NULL, 10), &pose, data));
    } else if (!strcmp(op, "status") && argc == 9) {
        t3_status s;
        s.accepted = (uint32_t)strtoul(argv[2], NULL, 10);
        s.crc_errors = (uint32_t)strtoul(argv[3], NULL, 10);
        s.mac_errors = (uint32_t)strtoul(argv[4], NULL, 10);
        s.replays = (uint32_t)strtoul(argv[5], NULL, 10);
        s.auth_mismatch = (uint32_t)strtoul(argv[6], NULL, 10);
        s.sequence_gaps = (uint32_t)strtoul(argv[7], NULL, 10);
        s.watchdog_stops = (uint32_t)strtoul(argv[8], NULL, 10);
        print_hex(data, t3_encode_status((uint8_t)strtoul(argv[1], NULL, 10), &s, data));
    } else if (!strcmp(op, "link") && argc == 5) {
        int k = 0;
        const uint8_t *key = NULL;
        if (strcmp(argv[1], "-")) {
            if ((k = unhex(argv[1], data2, DATA_MAX)) < 0) return -1;
            key = data2;
        }
        if (t3_link_init(&link_state, key, (size_t)k, (uint8_t)atoi(argv[2]),
                         (uint32_t)strtoul(argv[3], NULL, 10),
                         (uint16_t)strtoul(argv[4], NULL, 10)) != 0)
            printf("ERR");
        else
            printf("ok");
    } else if (!strcmp(op, "feed") && argc == 3) {
        uint32_t now = (uint32_t)strtoul(argv[1], NULL, 10);
        int i, first = 1;
        if ((n = unhex(argv[2], data, DATA_MAX)) < 0) return -1;
        printf("cmds=");
        for (i = 0; i < n; ++i) {
            t3_command cmd;
            if (t3_link_feed(&link_state, data[i], now, &cmd)) {
                printf("%s%u:%lu:%d:%d:%u:%u", first ? "" : ",", cmd.seq,
                       (unsigned long)cmd.counter, cmd.v, cmd.omega, cmd.stop,
                       cmd.authenticated);
                first = 0;
            }
        }
        print_stats(&link_state.rx.stats);
        printf(" buffered=%u", link_state.rx.len);
    } else if (!strcmp(op, "drive") && argc == 2) {
        int16_t v, w;
        uint8_t driving = t3_link_drive(&link_state, (uint32_t)strtoul(argv[1], NULL, 10), &v,
                                        &w);
        printf("%u %d %d %lu", driving, v, w, (unsigned long)link_state.wd.watchdog_stops);
    } else if (!strcmp(op, "next") && argc == 6) {
        t3_pose pose;
        pose_args(argv + 1, &pose);
        print_hex(data, t3_link_next_frame(&link_state, &pose, data));
    } else {
        return -1;
    }
    return 0;
}

int main(void)
{
    while (fgets(line, sizeof line, stdin)) {
        char *argv[12];
        int argc = 0;
        char *token = strtok(line, " \t\r\n");
        while (token && argc < 12) {
            argv[argc++] = token;
            token = strtok(NULL, " \t\r\n");
        }
        if (argc == 0) continue;
        if (handle(argc, argv) != 0) printf("BAD %s", argv[0]);
        printf("\n");
        fflush(stdout);
    }
    return 0;
}
