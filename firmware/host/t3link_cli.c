/*
 * t3link_cli: the t3link library behind a line protocol on stdin/stdout, for the host
 * tests (test/test_firmware.py compares every answer with the Python codec).
 *
 * One request per line, one answer line per request; byte strings are hex ("-" is the
 * empty one), doubles are C99 hex floats (Python float.hex()), so no value is rounded on
 * the way.  Integers are decimal.
 *
 *   crc HEX | cobs HEX | uncobs HEX | sha HEX | hmac KEY MSG
 *   chacha KEY COUNTER NONCE                      -> the 64-byte block
 *   cipherkey KEY C|T | robotkey MASTER ID        -> the 32-byte key
 *   fixed VALUE SCALE LIMIT                       -> CODE SATURATED
 *   pose X Y THETA V OMEGA                        -> X Y THETA V OMEGA SATURATED (codes)
 *   cmd KIND KEY|- COUNTER EPOCH ECHO V OMEGA STOP [ROBOT_ID]
 *                                                 -> wire hex (KIND normal|sync|hello|plain)
 *   tlm SEQ X Y THETA V OMEGA [KEY EPOCH TICK]    -> wire hex (with KEY: encrypted)
 *   seal TICK PAYLOAD BODIES|- KEY|- EPOCH ECHO_COUNTER FAILSAFE [ROBOT_ID] -> wire hex
 *   epoch KEY ROBOT_ID BOOT_COUNT SUB ENTROPY     -> epoch (t3_epoch_derive)
 *   epochs E...                                   -> ok (the epochs the link draws, in order)
 *   subs                                          -> the sub arguments it was asked with
 *   link KEY|- AUTH TIMEOUT_MS [ROBOT_ID]         -> ok | ERR
 *   feed NOW_MS HEX                               -> cmds=... counts=... buffered=N
 *   drive NOW_MS                                  -> DRIVING V OMEGA WATCHDOG_STOPS
 *   next X Y THETA V OMEGA                        -> wire hex of the link's next frame
 *   state                                         -> EPOCH TICK HAVE_LAST LAST ECHO FAILSAFE
 *   linkbytes                                     -> the t3_link struct, hex (secrets scan)
 *   eeprom HEX                                    -> ok (the emulated EEPROM's 14 bytes)
 *   boot WRITES TORN                              -> RESULT COUNT EEPROM_HEX: a boot whose
 *        power fails after WRITES byte writes (-1: never), the next write storing TORN
 *        (-1: nothing); RESULT is t3_bootcount_next's return (-1 after a failure)
 *   bootcount                                     -> the stored count
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "t3_bootcount.h"
#include "t3link.h"

#define LINE_MAX_CHARS 20000
#define DATA_MAX (LINE_MAX_CHARS / 2)
#define MAX_EPOCHS 64

static char line[LINE_MAX_CHARS];
static uint8_t data[DATA_MAX];
static uint8_t data2[DATA_MAX];
static t3_link link_state;
static uint32_t epochs[MAX_EPOCHS];
static unsigned n_epochs, next_epoch;
static uint16_t subs[MAX_EPOCHS];
static unsigned n_subs;
static uint8_t eeprom[T3_BOOTCOUNT_BYTES];
static long writes_left, torn_value;
static int power_lost;

static uint32_t queued_epoch(void *ctx, uint16_t sub)
{
    (void)ctx;
    if (n_subs < MAX_EPOCHS) subs[n_subs++] = sub;
    /* The tests give every epoch the link will draw; 0 (refused) shows a missing one. */
    return next_epoch < n_epochs ? epochs[next_epoch++] : 0;
}

static uint8_t ee_read(void *ctx, uint16_t addr)
{
    (void)ctx;
    return eeprom[addr % T3_BOOTCOUNT_BYTES];
}

/* The power fails after writes_left writes (-1: never): the next one stores torn_value
 * (-1: nothing), those after it nothing. */
static void ee_write(void *ctx, uint16_t addr, uint8_t value)
{
    (void)ctx;
    if (writes_left < 0) {
        eeprom[addr % T3_BOOTCOUNT_BYTES] = value;
    } else if (writes_left > 0) {
        eeprom[addr % T3_BOOTCOUNT_BYTES] = value;
        --writes_left;
    } else if (!power_lost) {
        if (torn_value >= 0) eeprom[addr % T3_BOOTCOUNT_BYTES] = (uint8_t)torn_value;
        power_lost = 1;
    }
}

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
static unsigned long integer(const char *s) { return strtoul(s, NULL, 10); }

static void pose_args(char **argv, t3_pose *pose)
{
    t3_pose_from_si(pose, number(argv[0]), number(argv[1]), number(argv[2]), number(argv[3]),
                    number(argv[4]));
}

/* A key argument: "-" is none (returns NULL), else hex expanded into *key. */
static const t3_hmac_key *key_arg(const char *s, t3_hmac_key *key, int *bad)
{
    int k;
    if (!strcmp(s, "-")) return NULL;
    k = unhex(s, data2, DATA_MAX);
    if (k < 1 || t3_hmac_init(key, data2, (size_t)k) != 0) *bad = 1;
    return key;
}

static void print_counts(const t3_counts *c)
{
    const uint32_t values[] = {c->accepted, c->crc_errors, c->mac_errors, c->sequence_gaps,
                               c->replays, c->stale, c->auth_mismatch, c->watchdog_stops,
                               c->unsynced, c->window_rejects, c->malformed,
                               c->failsafe_trips, c->bytes_in, c->overruns, c->hello,
                               c->failsafe_held, c->frames_lost, c->largest_gap,
                               c->epochs, c->dropped};
    size_t i;
    printf(" counts=");
    for (i = 0; i < sizeof values / sizeof values[0]; ++i)
        printf("%s%lu", i ? "," : "", (unsigned long)values[i]);
}

static int handle(int argc, char **argv)
{
    const char *op = argv[0];
    int n, bad = 0;
    t3_hmac_key key;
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
        uint8_t mac[T3_SHA256_DIGEST];
        int k = unhex(argv[1], data2, DATA_MAX);
        if (k < 0 || (n = unhex(argv[2], data, DATA_MAX)) < 0) return -1;
        if (t3_hmac_init(&key, data2, (size_t)k) != 0) return -1;
        t3_hmac(&key, data, (size_t)n, mac);
        print_hex(mac, sizeof mac);
    } else if (!strcmp(op, "chacha") && argc == 4) {
        uint8_t nonce[T3_CHACHA20_NONCE], block[T3_CHACHA20_BLOCK];
        if (unhex(argv[1], data, DATA_MAX) != T3_CHACHA20_KEY ||
            unhex(argv[3], nonce, sizeof nonce) != T3_CHACHA20_NONCE)
            return -1;
        t3_chacha20_block(data, (uint32_t)integer(argv[2]), nonce, block);
        print_hex(block, sizeof block);
    } else if ((!strcmp(op, "cipherkey") || !strcmp(op, "robotkey")) && argc == 3) {
        uint8_t out[32];
        if (key_arg(argv[1], &key, &bad) == NULL || bad) return -1;
        if (op[0] == 'c') t3_cipher_key(&key, (uint8_t)argv[2][0], out);
        else t3_robot_key(&key, (uint16_t)integer(argv[2]), out);
        print_hex(out, sizeof out);
    } else if (!strcmp(op, "fixed") && argc == 4) {
        uint8_t sat;
        long code = t3_fixed(number(argv[1]), number(argv[2]), (long)integer(argv[3]), &sat);
        printf("%ld %u", code, sat);
    } else if (!strcmp(op, "pose") && argc == 6) {
        t3_pose pose;
        pose_args(argv + 1, &pose);
        printf("%d %d %d %d %d %u", pose.x, pose.y, pose.theta, pose.v, pose.omega,
               pose.saturated);
    } else if (!strcmp(op, "cmd") && (argc == 9 || argc == 10)) {
        static const char *const kinds[] = {"normal", "sync", "hello", "plain"};
        uint8_t kind;
        const t3_hmac_key *k = key_arg(argv[2], &key, &bad);
        for (kind = 0; kind < 4 && strcmp(argv[1], kinds[kind]); ++kind) {}
        if (kind == 4 || bad || (k == NULL && kind != T3_KIND_PLAIN)) return -1;
        print_hex(data, t3_encode_command(kind, (uint32_t)integer(argv[3]),
                                          (uint32_t)integer(argv[4]),
                                          (uint32_t)integer(argv[5]), (int16_t)atoi(argv[6]),
                                          (int16_t)atoi(argv[7]), (uint8_t)atoi(argv[8]), k,
                                          (uint16_t)(argc == 10 ? integer(argv[9]) : 0),
                                          data));
    } else if (!strcmp(op, "tlm") && (argc == 7 || argc == 10)) {
        t3_pose pose;
        uint8_t raw[T3_TLM_BODY + T3_CRC_LEN];
        pose_args(argv + 2, &pose);
        t3_telemetry_body((uint8_t)integer(argv[1]), &pose, raw);
        if (argc == 10) {
            uint8_t tlm_key[T3_CHACHA20_KEY];
            if (key_arg(argv[7], &key, &bad) == NULL || bad) return -1;
            t3_cipher_key(&key, 'T', tlm_key);
            t3_telemetry_crypt(tlm_key, (uint32_t)integer(argv[8]), (uint32_t)integer(argv[9]),
                               raw);
        }
        print_hex(data, t3_frame(raw, T3_TLM_BODY, data));
    } else if (!strcmp(op, "seal") && (argc == 8 || argc == 9)) {
        uint8_t payload[7], bodies[T3_BLOCK_FRAMES - 1][T3_TLM_BODY];
        int m = unhex(argv[3], bodies[0], sizeof bodies);
        const t3_hmac_key *k = key_arg(argv[4], &key, &bad);
        if (unhex(argv[2], payload, 7) != 7 || bad || (m != 0 && m != (int)sizeof bodies))
            return -1;
        print_hex(data, t3_encode_seal((uint32_t)integer(argv[1]), payload,
                                       m ? (const uint8_t(*)[T3_TLM_BODY])bodies : NULL, k,
                                       (uint16_t)(argc == 9 ? integer(argv[8]) : 0),
                                       (uint32_t)integer(argv[5]), (uint32_t)integer(argv[6]),
                                       (uint8_t)atoi(argv[7]), data));
    } else if (!strcmp(op, "epoch") && argc == 6) {
        uint8_t entropy[T3_ENTROPY];
        if (key_arg(argv[1], &key, &bad) == NULL || bad ||
            unhex(argv[5], entropy, sizeof entropy) != T3_ENTROPY)
            return -1;
        printf("%lu", (unsigned long)t3_epoch_derive(&key, (uint16_t)integer(argv[2]),
                                                     (uint32_t)integer(argv[3]),
                                                     (uint16_t)integer(argv[4]), entropy));
    } else if (!strcmp(op, "epochs") && argc >= 2) {
        int i;
        n_epochs = next_epoch = n_subs = 0;
        for (i = 1; i < argc && n_epochs < MAX_EPOCHS; ++i)
            epochs[n_epochs++] = (uint32_t)integer(argv[i]);
        printf("ok");
    } else if (!strcmp(op, "subs") && argc == 1) {
        unsigned i;
        for (i = 0; i < n_subs; ++i) printf("%s%u", i ? " " : "", subs[i]);
        if (n_subs == 0) printf("-");
    } else if (!strcmp(op, "linkbytes") && argc == 1) {
        print_hex((const uint8_t *)&link_state, sizeof link_state);
    } else if (!strcmp(op, "eeprom") && argc == 2) {
        if (unhex(argv[1], eeprom, sizeof eeprom) != (int)sizeof eeprom) return -1;
        printf("ok");
    } else if (!strcmp(op, "bootcount") && argc == 1) {
        t3_eeprom ee = {ee_read, ee_write, NULL, 0};
        printf("%lu", (unsigned long)t3_bootcount_read(&ee));
    } else if (!strcmp(op, "boot") && argc == 3) {
        t3_eeprom ee = {ee_read, ee_write, NULL, 0};
        uint32_t count = 0;
        int result;
        writes_left = atol(argv[1]);
        torn_value = atol(argv[2]);
        power_lost = 0;
        result = t3_bootcount_next(&ee, &count);
        printf("%d %lu ", result, (unsigned long)count);
        print_hex(eeprom, sizeof eeprom);
    } else if (!strcmp(op, "link") && (argc == 4 || argc == 5)) {
        int k = 0;
        const uint8_t *secret = NULL;
        if (strcmp(argv[1], "-")) {
            if ((k = unhex(argv[1], data2, DATA_MAX)) < 0) return -1;
            secret = data2;
        }
        if (t3_link_init(&link_state, secret, (size_t)k, (uint8_t)atoi(argv[2]),
                         (uint16_t)(argc == 5 ? integer(argv[4]) : 0), queued_epoch, NULL,
                         (uint16_t)integer(argv[3])) != 0)
            printf("ERR");
        else
            printf("ok");
    } else if (!strcmp(op, "feed") && argc == 3) {
        uint32_t now = (uint32_t)integer(argv[1]);
        int i, first = 1;
        if ((n = unhex(argv[2], data, DATA_MAX)) < 0) return -1;
        printf("cmds=");
        for (i = 0; i < n; ++i) {
            t3_command cmd;
            if (t3_link_feed(&link_state, data[i], now, &cmd)) {
                printf("%s%lu:%d:%d:%u:%ld:%u", first ? "" : ",", (unsigned long)cmd.counter,
                       cmd.v, cmd.omega, cmd.stop,
                       cmd.echo_tick == 0xFFFFFFFFUL ? -1L : (long)cmd.echo_tick,
                       cmd.age_ticks);
                first = 0;
            }
        }
        if (first) printf("-");
        print_counts(&link_state.counts);
        printf(" buffered=%u", link_state.len);
    } else if (!strcmp(op, "drive") && argc == 2) {
        int16_t v, w;
        uint8_t driving = t3_link_drive(&link_state, (uint32_t)integer(argv[1]), &v, &w);
        printf("%u %d %d %lu", driving, v, w, (unsigned long)link_state.counts.watchdog_stops);
    } else if (!strcmp(op, "next") && argc == 6) {
        t3_pose pose;
        pose_args(argv + 1, &pose);
        print_hex(data, t3_link_next_frame(&link_state, &pose, data));
    } else if (!strcmp(op, "state") && argc == 1) {
        printf("%lu %lu %u %lu %lu %u", (unsigned long)link_state.epoch,
               (unsigned long)link_state.tick, link_state.have_last,
               (unsigned long)link_state.last, (unsigned long)link_state.echo_counter,
               link_state.failsafe);
    } else {
        return -1;
    }
    return 0;
}

int main(void)
{
    while (fgets(line, sizeof line, stdin)) {
        char *argv[16];
        int argc = 0;
        char *token = strtok(line, " \t\r\n");
        while (token && argc < 16) {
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
