/*
 * t3link: the robot's side of the t3mpc_ros radio link (docs/protocol.md), in C99.
 *
 * Fixed buffers only, no dynamic allocation, no floating point in the receive path.  The
 * main loop of a firmware calls
 *
 *     t3_link_feed(&link, byte, now_ms, &cmd)   for every received byte (1: cmd accepted)
 *     t3_link_drive(&link, now_ms, &v, &w)      at every control step (watchdog applied)
 *     t3_link_next_frame(&link, &pose, out)     once per 20 ms: telemetry, or STATUS when due
 *
 * and writes the returned bytes to its radio or serial port.  The protocol constants
 * below are those of docs/protocol.md; the tunables can be overridden with -D.
 */
#ifndef T3LINK_H
#define T3LINK_H

#include <stddef.h>
#include <stdint.h>

#include "t3_sha256.h"

#ifdef __cplusplus
extern "C" {
#endif

/* -- wire constants (docs/protocol.md sections 2, 4, 5) --------------------------------- */
#define T3_VERSION 1
#define T3_TYPE_COMMAND 0
#define T3_TYPE_TELEMETRY 1
#define T3_TYPE_STATUS 2
#define T3_FLAG_AUTH 0x08
#define T3_FLAG_STOP 0x04
#define T3_FLAG_SATURATED 0x04
#define T3_FLAG_SYNC 0x02
#define T3_MAC_LEN 4
#define T3_CRC_LEN 2
#define T3_KEY_MIN 16
#define T3_KEY_MAX 64
#define T3_TLM_BODY 10
#define T3_STATUS_BODY 14
/* Largest frame the robot writes: STATUS, 2 delimiters + COBS(14 + 2). */
#define T3_WIRE_MAX 19

/* -- tunables ------------------------------------------------------------------------- */
#ifndef T3_BUFFER_CAP
#define T3_BUFFER_CAP 64        /* bytes buffered without a delimiter (LinkSettings) */
#endif
#ifndef T3_REPLAY_WINDOW
#define T3_REPLAY_WINDOW 128
#endif
#ifndef T3_RESYNC_FRAMES
#define T3_RESYNC_FRAMES 4
#endif
#ifndef T3_STATUS_EVERY
#define T3_STATUS_EVERY 50
#endif
#ifndef T3_COMMAND_TIMEOUT_MS
#define T3_COMMAND_TIMEOUT_MS 200   /* docs/protocol.md section 10: 100-250 ms */
#endif

/* -- primitives ----------------------------------------------------------------------- */
/* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final XOR). */
uint16_t t3_crc16(const uint8_t *data, size_t len);
/* COBS-encode len <= 254 bytes into out (len + 1 bytes, no zero); returns len + 1. */
size_t t3_cobs_encode(const uint8_t *in, size_t len, uint8_t *out);
/* COBS-decode (no delimiters; in and out may be the same buffer): the decoded length, or
 * -1 if a code byte is zero or points past the end, or the input is empty. */
int t3_cobs_decode(const uint8_t *in, size_t len, uint8_t *out);
/* Frame raw bytes (len <= 254, CRC already appended): 00 COBS(raw) 00; returns len + 3. */
size_t t3_frame(const uint8_t *raw, size_t len, uint8_t *out);
/* value * scale rounded half away from zero (C lround), clamped to +-limit; *saturated
 * (may be NULL) is set when the rounded code lay beyond the limit (section 5.5).  A NaN
 * gives 0 and *saturated = 1 (the laptop does not use a SATURATED pose); +-inf clamps.
 * On AVR double is a 32-bit float, so codes there are those of the float value. */
long t3_fixed(double value, double scale, long limit, uint8_t *saturated);

/* -- receive side --------------------------------------------------------------------- */
typedef struct {
    uint32_t bytes_in;
    uint32_t frames_ok;      /* commands accepted */
    uint32_t crc_errors;
    uint32_t mac_errors;
    uint32_t auth_mismatch;
    uint32_t replays;
    uint32_t sequence_gaps;
    uint32_t frames_lost;
    uint32_t largest_gap;
    uint32_t malformed;
    uint32_t overruns;
    uint32_t resyncs;
    uint32_t foreign;        /* CRC-valid robot-stream frames (telemetry, STATUS): ignored */
} t3_stats;

typedef struct {
    uint32_t counter;        /* verified counter (unauthenticated: local extension of seq) */
    int16_t v;               /* mm/s, 0 in a STOP frame */
    int16_t omega;           /* mrad/s, 0 in a STOP frame */
    uint8_t seq;
    uint8_t stop;
    uint8_t authenticated;
} t3_command;

typedef struct {
    uint8_t last;            /* last accepted seq */
    uint8_t started;         /* a first frame was accepted */
    uint8_t stale_run;       /* consecutive frames outside the window */
    uint32_t extended;
} t3_seq_tracker;

typedef struct {
    t3_hmac_key key;
    uint8_t authenticate;
    uint32_t last_counter;
    uint8_t counter_synced;
    t3_seq_tracker plain;
    uint8_t buf[T3_BUFFER_CAP];
    uint8_t len;
    uint8_t skipping;
    t3_stats stats;
} t3_rx;

/* Start a receiver.  key == NULL with authenticate == 0 runs without MAC (bench work
 * only); otherwise key must be 16..64 bytes.  Returns 0, or -1 on a bad key/mode pair. */
int t3_rx_init(t3_rx *rx, const uint8_t *key, size_t key_len, uint8_t authenticate,
               uint32_t last_counter);
/* Feed one received byte; returns 1 and fills *cmd when it completed an accepted command. */
int t3_rx_byte(t3_rx *rx, uint8_t byte, t3_command *cmd);

/* -- transmit side -------------------------------------------------------------------- */
typedef struct {
    int16_t x, y, theta;     /* mm, mm, mrad (wrapped to [-pi, pi]) */
    int8_t v, omega;         /* 10 mm/s, 25 mrad/s */
    uint8_t saturated;
} t3_pose;

typedef struct {
    uint32_t accepted, crc_errors, mac_errors, replays, auth_mismatch;
    uint32_t sequence_gaps, watchdog_stops;
} t3_status;

/* Fixed-point pose from SI values (x, y m; theta rad, any value; v m/s; omega rad/s);
 * saturated is set when x, y, v or omega was clamped, or any value was not finite. */
void t3_pose_from_si(t3_pose *pose, double x, double y, double theta, double v, double omega);
/* Wire frames (delimiters included) into out[T3_WIRE_MAX]; return the byte count. */
size_t t3_encode_telemetry(uint8_t seq, const t3_pose *pose, uint8_t *out);
size_t t3_encode_status(uint8_t seq, const t3_status *status, uint8_t *out);

/* A COMMAND frame as the laptop's encoder makes it (docs/protocol.md 5.1-5.3): counter
 * 1..2^32-1, v in mm/s, omega in mrad/s (sent as 0 with stop); key NULL for an
 * unauthenticated frame (no sync then).  The robot never sends commands: this is for
 * a C laptop side and for the tests (the linker drops it from a robot's image). */
size_t t3_encode_command(uint32_t counter, uint8_t sync, int16_t v, int16_t omega,
                         uint8_t stop, const t3_hmac_key *key, uint8_t *out);

/* -- command watchdog (docs/protocol.md section 10) ----------------------------------- */
typedef struct {
    uint32_t arrival_ms;     /* arrival of the newest accepted command */
    uint16_t timeout_ms;
    int16_t v, omega;
    uint8_t have, stop, driving;
    uint32_t watchdog_stops; /* driving -> standing because the newest command timed out */
    uint32_t stops;          /* driving -> standing, any cause */
} t3_watchdog;

void t3_watchdog_init(t3_watchdog *wd, uint16_t timeout_ms);
void t3_watchdog_command(t3_watchdog *wd, const t3_command *cmd, uint32_t now_ms);
/* The command to apply now (0, 0 after a STOP, before any command, or after the timeout);
 * returns 1 while driving.  Call once per control step: it counts the stops. */
uint8_t t3_watchdog_step(t3_watchdog *wd, uint32_t now_ms, int16_t *v, int16_t *omega);

/* -- the robot's link: receiver + watchdog + its frame stream ------------------------- */
typedef struct {
    t3_rx rx;
    t3_watchdog wd;
    uint8_t seq;
    uint16_t frames;
} t3_link;

int t3_link_init(t3_link *link, const uint8_t *key, size_t key_len, uint8_t authenticate,
                 uint32_t last_counter, uint16_t timeout_ms);
int t3_link_feed(t3_link *link, uint8_t byte, uint32_t now_ms, t3_command *cmd);
uint8_t t3_link_drive(t3_link *link, uint32_t now_ms, int16_t *v, int16_t *omega);
/* The robot's counters as a STATUS frame reports them. */
void t3_link_status(const t3_link *link, t3_status *status);
/* The next frame of the robot's stream: a STATUS frame in place of every
 * T3_STATUS_EVERY-th one (frames 49, 99, ... counting the first as 0), else telemetry. */
size_t t3_link_next_frame(t3_link *link, const t3_pose *pose, uint8_t *out);

#ifdef __cplusplus
}
#endif

#endif
