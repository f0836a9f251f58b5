/*
 * t3link: the robot's end of the t3mpc_ros radio link, protocol version 3
 * (docs/protocol.md; the Python reference is t3mpc_ros.link's RobotLink), in C99.
 *
 * Fixed buffers only, no dynamic allocation, no floating point in the receive path.  A
 * firmware's main loop calls
 *
 *     t3_link_feed(&link, byte, now_ms, &cmd)   for every received byte (1: act on cmd)
 *     t3_link_drive(&link, now_ms, &v, &w)      at every control step (watchdog, fail-safe)
 *     t3_link_next_frame(&link, &pose, out)     once per 20 ms tick: telemetry, or the
 *                                               block's SEAL at every 10th tick
 *
 * and writes the returned bytes to its radio.  Epochs come from a function the firmware
 * provides (t3_epoch_derive over an EEPROM boot counter, t3_bootcount.h, and entropy
 * gathered at boot); the link asks for one at init (sub = 0), and with sub = 1, 2, ... when
 * its tick would reach 2^24 and on the stuck rule, so those epochs need no EEPROM write.
 *
 * Work per tick is bounded: at most T3_MAC_BUDGET MAC checks between two next_frame calls;
 * the cheap checks (CRC, layout, mode, echo freshness, placement) come first, and a
 * candidate that passes them once the budget is spent is dropped and counted (dropped).
 * After init the link holds no raw key: only the HMAC pad states and the two ChaCha20
 * keys (commands and telemetry are encrypted, encrypt-then-MAC).  A failed init leaves a
 * link that accepts nothing and never drives.
 * The protocol's tunables (LinkSettings defaults) can be overridden with -D.
 */
#ifndef T3LINK_H
#define T3LINK_H

#include <stddef.h>
#include <stdint.h>

#include "t3_chacha20.h"
#include "t3_drive.h"
#include "t3_sha256.h"

#ifdef __cplusplus
extern "C" {
#endif

/* -- wire constants (docs/protocol.md sections 4, 5) ---------------------------------- */
#define T3_VERSION 3
#define T3_TYPE_COMMAND 0
#define T3_TYPE_TELEMETRY 1
#define T3_TYPE_SEAL 2
#define T3_FLAG_AUTH 0x08
#define T3_FLAG_STOP 0x04
#define T3_FLAG_SYNC 0x02
#define T3_FLAG_HELLO 0x01
#define T3_FLAG_SATURATED 0x04
#define T3_FLAG_FAILSAFE 0x08
#define T3_MAC_LEN 4
#define T3_CRC_LEN 2
#define T3_KEY_MIN 16
#define T3_KEY_MAX 64
#define T3_TLM_BODY 10
#define T3_SEAL_BODY 9
#define T3_SEAL_PAGES 5          /* 0 ANNOUNCE, 1..4 STATUS */
#define T3_ENTROPY 8
#define T3_BLOCK_FRAMES 10
#define T3_TICK_LIMIT 0x1000000UL
/* Largest frame: SYNC/HELLO, 2 delimiters + COBS(10 + 4 + 2); the robot's own are <= 18. */
#define T3_WIRE_MAX 19

/* -- tunables (LinkSettings) ----------------------------------------------------------- */
#ifndef T3_BUFFER_CAP
#define T3_BUFFER_CAP 64
#endif
#ifndef T3_FRESHNESS_TICKS
#define T3_FRESHNESS_TICKS 10
#endif
#ifndef T3_PLACEMENT_TICKS
#define T3_PLACEMENT_TICKS 12
#endif
#ifndef T3_SYNC_WINDOW
#define T3_SYNC_WINDOW 65536UL
#endif
#ifndef T3_STUCK_LIMIT
#define T3_STUCK_LIMIT 3
#endif
#ifndef T3_FAILSAFE_LIMIT
#define T3_FAILSAFE_LIMIT 8
#endif
#ifndef T3_FAILSAFE_WINDOW_TICKS
#define T3_FAILSAFE_WINDOW_TICKS 50
#endif
#ifndef T3_FAILSAFE_RESUME
#define T3_FAILSAFE_RESUME 25
#endif
#ifndef T3_RESYNC_FRAMES
#define T3_RESYNC_FRAMES 4
#endif
#ifndef T3_SEQ_WINDOW
#define T3_SEQ_WINDOW 128
#endif
#ifndef T3_MAC_BUDGET
#define T3_MAC_BUDGET 2          /* MAC computations per tick (v3 section 5) */
#endif
#if T3_MAC_BUDGET < 1 || T3_MAC_BUDGET > 16
#error "T3_MAC_BUDGET must be 1..16"
#endif
#ifndef T3_COMMAND_TIMEOUT_MS
#define T3_COMMAND_TIMEOUT_MS 200   /* docs/protocol.md section 13: 100-250 ms */
#endif

/* -- primitives ----------------------------------------------------------------------- */
/* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final XOR). */
uint16_t t3_crc16(const uint8_t *data, size_t len);
/* COBS-encode len <= 254 bytes into out (len + 1 bytes, no zero); returns len + 1. */
size_t t3_cobs_encode(const uint8_t *in, size_t len, uint8_t *out);
/* COBS-decode (no delimiters; in and out may be the same buffer): the decoded length, or
 * -1 if a code byte is zero or points past the end, or the input is empty. */
int t3_cobs_decode(const uint8_t *in, size_t len, uint8_t *out);
/* Append the CRC to raw[0..len) (raw needs 2 more bytes) and write 00 COBS(raw) 00 to out;
 * returns len + 5. */
size_t t3_frame(uint8_t *raw, size_t len, uint8_t *out);
/* lround(value * scale) clamped to +-limit; *saturated (may be NULL) is set when the
 * rounded code lay beyond the limit (section 5.5).  A NaN gives 0 and *saturated = 1 (the
 * laptop does not use a SATURATED pose); +-inf clamps.  On AVR double is a 32-bit float, so
 * codes there are those of the float value. */
long t3_fixed(double value, double scale, long limit, uint8_t *saturated);

/* -- frames --------------------------------------------------------------------------- */
typedef struct {
    int16_t x, y, theta;     /* mm, mm, mrad (wrapped to [-pi, pi]) */
    int8_t v, omega;         /* 10 mm/s, 25 mrad/s */
    uint8_t saturated;
} t3_pose;

/* Fixed-point pose from SI values (x, y m; theta rad, any value; v m/s; omega rad/s);
 * saturated is set when x, y, v or omega was clamped, or any value was not finite. */
void t3_pose_from_si(t3_pose *pose, double x, double y, double theta, double v, double omega);
/* The 10-byte body of a TELEMETRY frame (section 5.4), in clear. */
void t3_telemetry_body(uint8_t seq, const t3_pose *pose, uint8_t body[T3_TLM_BODY]);

/* -- keys and ciphers (v3 sections 3, 4) ------------------------------------------------ */
/* A direction's ChaCha20 key: HMAC-SHA256(key, 'K' || dir), dir 'C' (commands) or 'T'
 * (telemetry). */
void t3_cipher_key(const t3_hmac_key *key, uint8_t dir, uint8_t out[T3_CHACHA20_KEY]);
/* A robot's key from a fleet's master key: HMAC-SHA256(master, 'I' || robot_id u16). */
void t3_robot_key(const t3_hmac_key *master, uint16_t robot_id, uint8_t out[32]);
/* XOR a telemetry body's 8 value bytes (offsets 2..9) with its keystream: bytes
 * 8 (tick mod 8) .. + 7 of block tick >> 3 under tlm_key, nonce epoch u32 || 8 zeros. */
void t3_telemetry_crypt(const uint8_t tlm_key[T3_CHACHA20_KEY], uint32_t epoch,
                        uint32_t tick, uint8_t body[T3_TLM_BODY]);

#define T3_KIND_NORMAL 0
#define T3_KIND_SYNC 1
#define T3_KIND_HELLO 2
#define T3_KIND_PLAIN 3
/* A COMMAND frame as the laptop makes it (section 5.1-5.3) into out[T3_WIRE_MAX]; returns
 * its length.  v, omega in mm/s and mrad/s (0 with stop, then encrypted as NORMAL and
 * SYNC values are; HELLO is always STOP with epoch = echo_tick = 0, in clear); key NULL
 * only for PLAIN.  The robot never sends commands: this is for a C laptop side and for the
 * tests (the linker drops it from a robot's image; it derives K_cmd on every call). */
size_t t3_encode_command(uint8_t kind, uint32_t counter, uint32_t epoch, uint32_t echo_tick,
                         int16_t v, int16_t omega, uint8_t stop, const t3_hmac_key *key,
                         uint16_t robot_id, uint8_t *out);
/* The SEAL page of a tick (a multiple of 10): 0 ANNOUNCE on even blocks, 1..4 on odd. */
uint8_t t3_seal_page(uint32_t tick);
/* A SEAL frame from its parts (section 5.6): bodies holds the nine telemetry bodies of the
 * block as on the wire (encrypted; NULL at tick 0), payload the 7 page bytes; key NULL:
 * zero MAC.  The link itself hashes the bodies as it sends them and does not keep them. */
size_t t3_encode_seal(uint32_t tick, const uint8_t payload[7],
                      const uint8_t bodies[][T3_TLM_BODY], const t3_hmac_key *key,
                      uint16_t robot_id, uint32_t epoch, uint32_t echo_counter,
                      uint8_t failsafe, uint8_t *out);

/* -- the robot's link ----------------------------------------------------------------- */
/* Counters in the current epoch: the STATUS pages' sixteen, then those not on the wire.
 * Page 4 is dropped, overruns, failsafe_held, hello. */
typedef struct {
    uint32_t accepted, crc_errors, mac_errors, sequence_gaps;        /* page 1 */
    uint32_t replays, stale, auth_mismatch, watchdog_stops;          /* page 2 */
    uint32_t unsynced, window_rejects, malformed, failsafe_trips;    /* page 3 */
    uint32_t bytes_in, overruns, hello, failsafe_held, frames_lost, largest_gap, epochs;
    uint32_t dropped;        /* page 4: candidates left unchecked, the tick's budget spent */
} t3_counts;

typedef struct {
    uint32_t counter;        /* verified counter (plain: local extension of seq) */
    int16_t v;               /* mm/s, 0 with STOP */
    int16_t omega;           /* mrad/s, 0 with STOP */
    uint8_t stop;
    uint8_t age_ticks;       /* robot ticks between the echoed tick and the newest frame */
    uint32_t echo_tick;      /* verified echoed tick (plain: 0xFFFFFFFF) */
} t3_command;

/* A new epoch, never 0, never repeating for the key: sub is 0 at init and counts the
 * epochs the link started since (stuck rule, tick limit; it wraps to 0 after 65535, so a
 * function that sees sub = 0 again must take a new boot count).  It may read the link's
 * key (t3_epoch_derive(&link->key, ...)): it is expanded before the first call. */
typedef uint32_t (*t3_epoch_fn)(void *ctx, uint16_t sub);

typedef struct {
    /* configuration: the HMAC pad states and the ChaCha20 keys, never the raw key */
    t3_hmac_key key;
    uint8_t cmd_key[T3_CHACHA20_KEY], tlm_key[T3_CHACHA20_KEY];
    uint8_t authenticate;
    uint8_t failed;          /* init failed: accept nothing, never drive */
    uint16_t robot_id;
    t3_epoch_fn epoch_fn;
    void *epoch_ctx;
    uint16_t sub;            /* epochs started since init */
    uint8_t budget;          /* MAC checks left in this tick */
    /* keystream blocks in use (one serves 16 commands or 8 telemetry frames) */
    uint8_t cmd_stream[T3_CHACHA20_BLOCK], tlm_stream[T3_CHACHA20_BLOCK];
    uint32_t cmd_block, tlm_block;
    uint8_t have_cmd_stream, have_tlm_stream;
    /* epoch state (docs/protocol.md 7.1) */
    uint32_t epoch;
    uint32_t tick;           /* tick of the next frame */
    uint32_t last;           /* highest counter accepted in this epoch (if have_last) */
    uint32_t last_tick;
    uint32_t echo_counter;
    uint32_t failures[T3_FAILSAFE_LIMIT];   /* ticks of the latest MAC failures (ring) */
    uint8_t n_failures, next_failure;
    uint8_t have_last, failsafe, stuck;
    uint16_t fresh_run;
    uint16_t since_accept;   /* frames received since the last accept (corrupted ones too) */
    /* plain (unauthenticated) sequence */
    uint8_t plain_last, plain_started, plain_run, plain_run_seq;
    uint32_t plain_extended;
    /* the block's running SEAL MAC (inner hash: 'R' epoch tick bodies...) */
    t3_sha256 seal;
    /* receive buffer */
    uint8_t buf[T3_BUFFER_CAP];
    uint8_t len, skipping;
    /* command watchdog (section 13) */
    uint32_t arrival_ms;
    uint16_t timeout_ms;
    int16_t v, omega;
    uint8_t have_cmd, stop, driving;
    t3_counts counts;
} t3_link;

/* Start the link: key of 16..64 bytes with authenticate = 1, or key NULL with
 * authenticate = 0 (bench work only); robot_id binds every MAC to this robot (0 for a lone
 * robot, 1..N in a fleet); epoch_fn gives the epochs; timeout_ms is the watchdog's.
 * Returns 0, or -1 on a bad key/mode pair or no epoch_fn: then the link accepts nothing
 * and never drives (t3_link_drive gives 0, 0), and t3_link_next_frame still sends frames
 * (no MAC, the FAILSAFE flag set).  The key is expanded and not kept; the caller's buffer
 * is the caller's to wipe (t3_wipe). */
int t3_link_init(t3_link *link, const uint8_t *key, size_t key_len, uint8_t authenticate,
                 uint16_t robot_id, t3_epoch_fn epoch_fn, void *epoch_ctx,
                 uint16_t timeout_ms);
/* A new epoch (epoch_fn with the next sub), tick 0, no counter, counters 0 (bytes_in kept). */
void t3_link_new_epoch(t3_link *link);
/* Feed one received byte; returns 1 and fills *cmd when it completed a command to act on
 * (the watchdog takes it at now_ms). */
int t3_link_feed(t3_link *link, uint8_t byte, uint32_t now_ms, t3_command *cmd);
/* The command to apply now: (0, 0) after STOP, before any command, after the timeout (the
 * age now_ms - arrival as an unsigned 32-bit difference: right across the wrap of the
 * millisecond clock, and a time before the arrival is 49 days old), and while the
 * fail-safe is latched; returns 1 while driving.  Call once per control step: it counts
 * the watchdog's stops (watchdog_stops). */
uint8_t t3_link_drive(t3_link *link, uint32_t now_ms, int16_t *v, int16_t *omega);
/* The robot's frame for this tick into out[T3_WIRE_MAX]: telemetry of pose (encrypted), or
 * the SEAL when the tick is a multiple of 10; returns its length.  It starts a new tick's
 * MAC budget. */
size_t t3_link_next_frame(t3_link *link, const t3_pose *pose, uint8_t *out);

/* The epoch of v3 section 6: the first 4 bytes (LE) of HMAC-SHA256(key, 'E' || robot_id
 * u16 || boot_count u32 || sub u16 || entropy[8]) (1 if they are 0).  The firmware
 * increments and writes its EEPROM boot counter (t3_bootcount.h) before using it. */
uint32_t t3_epoch_derive(const t3_hmac_key *key, uint16_t robot_id, uint32_t boot_count,
                         uint16_t sub, const uint8_t entropy[T3_ENTROPY]);

#ifdef __cplusplus
}
#endif

#endif
