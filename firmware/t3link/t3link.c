/* t3link: the robot's end of the radio link (protocol v3), see t3link.h and
 * docs/protocol.md. */
#include "t3link.h"

#include <math.h>
#include <string.h>

#ifdef __AVR__
#include <util/crc16.h>
#endif

#define HEADER(type, flags) ((uint8_t)((T3_VERSION << 6) | ((type) << 4) | (flags)))
#define CMD_BODY 6
#define CMD_SYNC_BODY 10
#define NIBBLE 0x0F

/* -- primitives ----------------------------------------------------------------------- */

uint16_t t3_crc16(const uint8_t *data, size_t len)
{
    uint16_t crc = 0xFFFF;
    while (len--) {
#ifdef __AVR__
        crc = _crc_xmodem_update(crc, *data++);     /* the same polynomial, MSB first */
#else
        uint8_t bit;
        crc ^= (uint16_t)(*data++) << 8;
        for (bit = 0; bit < 8; ++bit)
            crc = (uint16_t)((crc & 0x8000) ? (crc << 1) ^ 0x1021 : crc << 1);
#endif
    }
    return crc;
}

size_t t3_cobs_encode(const uint8_t *in, size_t len, uint8_t *out)
{
    /* Frames are far below 254 bytes, so no block is ever full: one code byte per zero,
     * plus the first. */
    size_t code_at = 0, o = 1, i;
    uint8_t code = 1;
    for (i = 0; i < len; ++i) {
        if (in[i]) {
            out[o++] = in[i];
            ++code;
        } else {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        }
    }
    out[code_at] = code;
    return o;
}

int t3_cobs_decode(const uint8_t *in, size_t len, uint8_t *out)
{
    size_t i = 0, o = 0;
    if (len == 0) return -1;
    while (i < len) {
        uint8_t code = in[i];
        size_t end = i + code, k;
        if (code == 0 || end > len) return -1;
        for (k = i + 1; k < end; ++k) {
            if (in[k] == 0) return -1;
            out[o++] = in[k];       /* o <= k: decoding in place is safe */
        }
        i = end;
        if (code != 0xFF && i < len) out[o++] = 0;
    }
    return (int)o;
}

static void put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

static void put32(uint8_t *p, uint32_t v)
{
    put16(p, (uint16_t)v);
    put16(p + 2, (uint16_t)(v >> 16));
}

size_t t3_frame(uint8_t *raw, size_t len, uint8_t *out)
{
    size_t n;
    put16(raw + len, t3_crc16(raw, len));
    out[0] = 0;
    n = t3_cobs_encode(raw, len + T3_CRC_LEN, out + 1);
    out[n + 1] = 0;
    return n + 2;
}

long t3_fixed(double value, double scale, long limit, uint8_t *saturated)
{
    double scaled = value * scale;
    long code;
    uint8_t sat = 0;
    if (scaled != scaled) {
        /* NaN (a failed sensor): never a number on the wire; 0, flagged saturated. */
        code = 0;
        sat = 1;
    } else if (scaled > (double)limit + 1.0 || scaled < -(double)limit - 1.0) {
        /* Far out of range or infinite: clamp before the conversion, which could
         * overflow. */
        code = scaled > 0 ? limit : -limit;
        sat = 1;
    } else {
        code = lround(scaled);
        if (code > limit || code < -limit) {
            code = code > 0 ? limit : -limit;
            sat = 1;
        }
    }
    if (saturated) *saturated = sat;
    return code;
}

static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

static uint32_t get32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}


/* -- frames --------------------------------------------------------------------------- */

static double wrap_pi(double theta)
{
#ifdef __AVR__
    /* avr-libc has no remainder(); the float result is within its own rounding. */
    const double two_pi = 6.283185307179586;
    return theta - two_pi * floor(theta / two_pi + 0.5);
#else
    return remainder(theta, 2.0 * 3.141592653589793);   /* exact, in [-pi, pi] */
#endif
}

void t3_pose_from_si(t3_pose *pose, double x, double y, double theta, double v, double omega)
{
    /* A wrapped theta is within +-3142 mrad: its flag is set only for a non-finite one. */
    uint8_t sx, sy, st, sv, sw;
    pose->x = (int16_t)t3_fixed(x, 1000.0, 32767, &sx);
    pose->y = (int16_t)t3_fixed(y, 1000.0, 32767, &sy);
    pose->theta = (int16_t)t3_fixed(wrap_pi(theta), 1000.0, 32767, &st);
    pose->v = (int8_t)t3_fixed(v, 100.0, 127, &sv);
    pose->omega = (int8_t)t3_fixed(omega, 40.0, 127, &sw);
    pose->saturated = (uint8_t)(sx | sy | st | sv | sw);
}

void t3_telemetry_body(uint8_t seq, const t3_pose *pose, uint8_t body[T3_TLM_BODY])
{
    body[0] = HEADER(T3_TYPE_TELEMETRY, pose->saturated ? T3_FLAG_SATURATED : 0);
    body[1] = seq;
    put16(body + 2, (uint16_t)pose->x);
    put16(body + 4, (uint16_t)pose->y);
    put16(body + 6, (uint16_t)pose->theta);
    body[8] = (uint8_t)pose->v;
    body[9] = (uint8_t)pose->omega;
}

/* -- keys and ciphers ------------------------------------------------------------------ */

void t3_cipher_key(const t3_hmac_key *key, uint8_t dir, uint8_t out[T3_CHACHA20_KEY])
{
    uint8_t message[2];
    message[0] = 'K';
    message[1] = dir;
    t3_hmac(key, message, sizeof message, out);
}

void t3_robot_key(const t3_hmac_key *master, uint16_t robot_id, uint8_t out[32])
{
    uint8_t message[3];
    message[0] = 'I';
    put16(message + 1, robot_id);
    t3_hmac(master, message, sizeof message, out);
}

static void xor_bytes(uint8_t *p, const uint8_t *stream, uint8_t n)
{
    while (n--) *p++ ^= *stream++;
}

static const uint8_t zero_nonce[T3_CHACHA20_NONCE] = {0};

/* Keystream block `block` in cache[], computed only when it is not the one held. */
static const uint8_t *keystream(const uint8_t key[T3_CHACHA20_KEY],
                                const uint8_t nonce[T3_CHACHA20_NONCE], uint32_t block,
                                uint8_t cache[T3_CHACHA20_BLOCK], uint32_t *held,
                                uint8_t *have)
{
    if (!*have || *held != block) {
        t3_chacha20_block(key, block, nonce, cache);
        *held = block;
        *have = 1;
    }
    return cache;
}

void t3_telemetry_crypt(const uint8_t tlm_key[T3_CHACHA20_KEY], uint32_t epoch,
                        uint32_t tick, uint8_t body[T3_TLM_BODY])
{
    uint8_t nonce[T3_CHACHA20_NONCE] = {0}, block[T3_CHACHA20_BLOCK], have = 0;
    uint32_t held;
    put32(nonce, epoch);
    xor_bytes(body + 2, keystream(tlm_key, nonce, tick >> 3, block, &held, &have) +
                            8 * (tick & 7), 8);
}

/* The 4 value bytes of command `counter` XORed with their keystream (v3 section 4). */
static void command_crypt(const uint8_t cmd_key[T3_CHACHA20_KEY], uint32_t counter,
                          uint8_t values[4])
{
    uint8_t block[T3_CHACHA20_BLOCK], have = 0;
    uint32_t held;
    xor_bytes(values, keystream(cmd_key, zero_nonce, counter >> 4, block, &held, &have) +
                          4 * (counter & 15), 4);
}

/* v3 section 3: the command MAC input
 * 'C' || robot_id || epoch || counter || echo_tick || body. */
static void command_mac(const t3_hmac_key *key, uint16_t robot_id, uint32_t epoch,
                        uint32_t counter, uint32_t echo_tick, const uint8_t *body,
                        uint8_t len, uint8_t mac[T3_SHA256_DIGEST])
{
    uint8_t prefix[15];
    t3_sha256 ctx;
    prefix[0] = 'C';
    put16(prefix + 1, robot_id);
    put32(prefix + 3, epoch);
    put32(prefix + 7, counter);
    put32(prefix + 11, echo_tick);
    t3_hmac_begin(key, &ctx);
    t3_sha256_update(&ctx, prefix, sizeof prefix);
    t3_sha256_update(&ctx, body, len);
    t3_hmac_end(key, &ctx, mac);
}

size_t t3_encode_command(uint8_t kind, uint32_t counter, uint32_t epoch, uint32_t echo_tick,
                         int16_t v, int16_t omega, uint8_t stop, const t3_hmac_key *key,
                         uint16_t robot_id, uint8_t *out)
{
    uint8_t raw[CMD_SYNC_BODY + T3_MAC_LEN + T3_CRC_LEN];
    uint8_t n, at;
    if (kind == T3_KIND_HELLO) {
        stop = 1;
        epoch = echo_tick = 0;
    }
    if (stop) v = omega = 0;
    if (kind == T3_KIND_PLAIN) {
        raw[0] = HEADER(T3_TYPE_COMMAND, stop ? T3_FLAG_STOP : 0);
        raw[1] = (uint8_t)counter;
        put16(raw + 2, (uint16_t)v);
        put16(raw + 4, (uint16_t)omega);
        return t3_frame(raw, CMD_BODY, out);
    }
    raw[0] = HEADER(T3_TYPE_COMMAND, T3_FLAG_AUTH | (stop ? T3_FLAG_STOP : 0) |
                                         (kind != T3_KIND_NORMAL ? T3_FLAG_SYNC : 0) |
                                         (kind == T3_KIND_HELLO ? T3_FLAG_HELLO : 0));
    at = 1;
    if (kind != T3_KIND_NORMAL) {
        put32(raw + 1, counter);
        at = 5;
    }
    raw[at] = (uint8_t)((counter & NIBBLE) << 4 | (echo_tick & NIBBLE));
    put16(raw + at + 1, (uint16_t)v);
    put16(raw + at + 3, (uint16_t)omega);
    n = (uint8_t)(at + 5);
    if (kind != T3_KIND_HELLO) {
        /* Encrypt, then MAC what is sent. */
        uint8_t cmd_key[T3_CHACHA20_KEY];
        t3_cipher_key(key, 'C', cmd_key);
        command_crypt(cmd_key, counter, raw + at + 1);
        t3_wipe(cmd_key, sizeof cmd_key);
    }
    {
        uint8_t mac[T3_SHA256_DIGEST];
        command_mac(key, robot_id, epoch, counter, echo_tick, raw, n, mac);
        memcpy(raw + n, mac, T3_MAC_LEN);
    }
    return t3_frame(raw, n + T3_MAC_LEN, out);
}

uint8_t t3_seal_page(uint32_t tick)
{
    uint32_t block = tick / T3_BLOCK_FRAMES;
    return (uint8_t)(block % 2 == 0 ? 0 : 1 + (block / 2) % (T3_SEAL_PAGES - 1));
}

/* Start the inner hash of a SEAL MAC: 'R' || robot_id || epoch || the seal's tick. */
static void seal_begin(const t3_hmac_key *key, t3_sha256 *ctx, uint16_t robot_id,
                       uint32_t epoch, uint32_t tick)
{
    uint8_t prefix[11];
    prefix[0] = 'R';
    put16(prefix + 1, robot_id);
    put32(prefix + 3, epoch);
    put32(prefix + 7, tick);
    t3_hmac_begin(key, ctx);
    t3_sha256_update(ctx, prefix, sizeof prefix);
}

/* Finish a SEAL: raw[0..9) is its body; the MAC (ANNOUNCE: over the full echo counter too)
 * and the frame go to out. */
static size_t seal_finish(const t3_hmac_key *key, t3_sha256 *ctx, uint8_t *raw,
                          uint32_t echo_counter, uint8_t *out)
{
    if (key) {
        uint8_t mac[T3_SHA256_DIGEST];
        t3_sha256_update(ctx, raw, T3_SEAL_BODY);
        if ((raw[0] & 0x07) == 0) {
            uint8_t echo[4];
            put32(echo, echo_counter);
            t3_sha256_update(ctx, echo, sizeof echo);
        }
        t3_hmac_end(key, ctx, mac);
        memcpy(raw + T3_SEAL_BODY, mac, T3_MAC_LEN);
    } else {
        memset(raw + T3_SEAL_BODY, 0, T3_MAC_LEN);
    }
    return t3_frame(raw, T3_SEAL_BODY + T3_MAC_LEN, out);
}

static void seal_head(uint8_t *raw, uint32_t tick, const uint8_t payload[7], uint8_t failsafe)
{
    raw[0] = HEADER(T3_TYPE_SEAL, t3_seal_page(tick) | (failsafe ? T3_FLAG_FAILSAFE : 0));
    raw[1] = (uint8_t)tick;
    memcpy(raw + 2, payload, 7);
}

size_t t3_encode_seal(uint32_t tick, const uint8_t payload[7],
                      const uint8_t bodies[][T3_TLM_BODY], const t3_hmac_key *key,
                      uint16_t robot_id, uint32_t epoch, uint32_t echo_counter,
                      uint8_t failsafe, uint8_t *out)
{
    uint8_t raw[T3_SEAL_BODY + T3_MAC_LEN + T3_CRC_LEN];
    t3_sha256 ctx;
    seal_head(raw, tick, payload, failsafe);
    if (key) {
        uint8_t i;
        seal_begin(key, &ctx, robot_id, epoch, tick);
        for (i = 0; bodies && tick && i < T3_BLOCK_FRAMES - 1; ++i)
            t3_sha256_update(&ctx, bodies[i], T3_TLM_BODY);
    }
    return seal_finish(key, &ctx, raw, echo_counter, out);
}

uint32_t t3_epoch_derive(const t3_hmac_key *key, uint16_t robot_id, uint32_t boot_count,
                         uint16_t sub, const uint8_t entropy[T3_ENTROPY])
{
    uint8_t message[9 + T3_ENTROPY], mac[T3_SHA256_DIGEST];
    uint32_t epoch;
    message[0] = 'E';
    put16(message + 1, robot_id);
    put32(message + 3, boot_count);
    put16(message + 7, sub);
    memcpy(message + 9, entropy, T3_ENTROPY);
    t3_hmac(key, message, sizeof message, mac);
    epoch = get32(mac);
    return epoch ? epoch : 1;
}

/* -- the robot's link: epochs ----------------------------------------------------------- */

static void block_begin(t3_link *link, uint32_t seal_tick)
{
    if (link->authenticate)
        seal_begin(&link->key, &link->seal, link->robot_id, link->epoch, seal_tick);
}

void t3_link_new_epoch(t3_link *link)
{
    uint32_t bytes_in = link->counts.bytes_in, epochs = link->counts.epochs + 1;
    uint32_t epoch;
    if (link->failed) return;                  /* no epoch_fn to ask, nothing to reset */
    epoch = link->epoch_fn(link->epoch_ctx, link->sub++);
    link->epoch = epoch ? epoch : 1;           /* the function must never give 0 */
    link->have_tlm_stream = 0;                 /* its nonce is the epoch */
    memset(&link->counts, 0, sizeof link->counts);
    link->counts.bytes_in = bytes_in;
    link->counts.epochs = epochs;
    link->tick = 0;
    link->have_last = 0;
    link->last = link->last_tick = 0;
    link->echo_counter = 0;
    link->n_failures = link->next_failure = 0;
    link->failsafe = 0;
    link->fresh_run = 0;
    link->stuck = 0;
    link->since_accept = 0;
    block_begin(link, 0);
}

int t3_link_init(t3_link *link, const uint8_t *key, size_t key_len, uint8_t authenticate,
                 uint16_t robot_id, t3_epoch_fn epoch_fn, void *epoch_ctx,
                 uint16_t timeout_ms)
{
    t3_wipe(link, sizeof *link);
    /* Until it is known to be good the link is failed: it accepts nothing, drives never,
     * and its SEALs carry the FAILSAFE flag. */
    link->failed = 1;
    link->failsafe = 1;
    if (epoch_fn == NULL) return -1;
    if (authenticate) {
        if (key == NULL || key_len < T3_KEY_MIN || key_len > T3_KEY_MAX) return -1;
        t3_hmac_init(&link->key, key, key_len);
        t3_cipher_key(&link->key, 'C', link->cmd_key);
        t3_cipher_key(&link->key, 'T', link->tlm_key);
    } else if (key != NULL) {
        return -1;
    }
    link->failed = 0;
    link->failsafe = 0;
    link->authenticate = authenticate ? 1 : 0;
    link->robot_id = robot_id;
    link->epoch_fn = epoch_fn;
    link->epoch_ctx = epoch_ctx;
    link->timeout_ms = timeout_ms;
    link->budget = T3_MAC_BUDGET;
    t3_link_new_epoch(link);
    return 0;
}

/* -- the robot's link: receiving (docs/protocol.md 7.3, 7.4) ---------------------------- */

typedef struct {
    uint8_t kind, stop, nibble, echo, body_len;
    uint32_t counter;
    int16_t v, omega;        /* PLAIN only: NORMAL and SYNC values are decrypted on accept */
    uint8_t *body, *values;
    const uint8_t *mac;
} wire_command;

/* parse_payload for a command: 0 if malformed (section 4 and 5 layout rules). */
static int parse_command(uint8_t *p, uint8_t n, wire_command *c)
{
    uint8_t flags = p[0] & 0x0F;
    uint8_t auth = flags & T3_FLAG_AUTH, sync = flags & T3_FLAG_SYNC;
    uint8_t hello = flags & T3_FLAG_HELLO;
    uint8_t *values;
    c->stop = (flags & T3_FLAG_STOP) != 0;
    c->body = p;
    c->counter = 0;
    if (!auth) {
        if (sync || hello || n != CMD_BODY) return 0;
        c->kind = T3_KIND_PLAIN;
        c->nibble = p[1];
        c->echo = 0;
        c->body_len = CMD_BODY;
        values = p + 2;
    } else if (sync) {
        uint8_t ce = p[5];
        if (n != CMD_SYNC_BODY + T3_MAC_LEN || (hello && !c->stop)) return 0;
        c->kind = hello ? T3_KIND_HELLO : T3_KIND_SYNC;
        c->counter = get32(p + 1);
        c->nibble = ce >> 4;
        c->echo = ce & NIBBLE;
        c->body_len = CMD_SYNC_BODY;
        values = p + 6;
        /* The SYNC frame repeats the counter's low nibble; HELLO echoes nothing. */
        if (c->nibble != (c->counter & NIBBLE) || c->counter == 0 ||
            (hello && (c->echo || get16(values) || get16(values + 2))))
            return 0;
    } else {
        if (hello || n != CMD_BODY + T3_MAC_LEN) return 0;
        c->kind = T3_KIND_NORMAL;
        c->nibble = p[1] >> 4;
        c->echo = p[1] & NIBBLE;
        c->body_len = CMD_BODY;
        values = p + 2;
    }
    c->mac = p + c->body_len;
    c->values = values;
    c->v = c->stop ? 0 : (int16_t)get16(values);
    c->omega = c->stop ? 0 : (int16_t)get16(values + 2);
    return 1;
}

/* The robot's newest frame, as a signed tick (-1 before the first frame). */
static int32_t newest(const t3_link *link) { return (int32_t)link->tick - 1; }

/* Take one MAC check from this tick's budget: 0 (and the candidate counted as dropped,
 * nothing else changed) when it is spent. */
static int spend(t3_link *link)
{
    if (link->budget == 0) {
        link->counts.dropped++;
        return 0;
    }
    link->budget--;
    return 1;
}

/* Check a command MAC (constant time); a failure counts towards the fail-safe. */
static int mac_ok(t3_link *link, uint32_t epoch, uint32_t counter, uint32_t echo_tick,
                  const wire_command *c)
{
    uint8_t mac[T3_SHA256_DIGEST];
    int32_t now = newest(link);
    command_mac(&link->key, link->robot_id, epoch, counter, echo_tick, c->body, c->body_len,
                mac);
    if (t3_equal(mac, c->mac, T3_MAC_LEN)) return 1;
    link->counts.mac_errors++;
    link->failures[link->next_failure] = (uint32_t)now;
    link->next_failure = (uint8_t)((link->next_failure + 1) % T3_FAILSAFE_LIMIT);
    if (link->n_failures < T3_FAILSAFE_LIMIT) link->n_failures++;
    link->fresh_run = 0;
    /* failsafe_limit failures within the window: the oldest of the ring is recent enough. */
    if (!link->failsafe && link->n_failures == T3_FAILSAFE_LIMIT &&
        now - (int32_t)link->failures[link->next_failure] < T3_FAILSAFE_WINDOW_TICKS) {
        link->failsafe = 1;
        link->counts.failsafe_trips++;
    }
    return 0;
}

static void gap(t3_counts *counts, uint32_t skipped)
{
    counts->sequence_gaps++;
    counts->frames_lost += skipped;
    if (skipped > counts->largest_gap) counts->largest_gap = skipped;
}

/* One more frame since the last accept (the placement bound, 7.3). */
static void received(t3_link *link)
{
    if (link->since_accept < 0xFFFF) link->since_accept++;
}

static void stuck_sync(t3_link *link)
{
    if (++link->stuck >= T3_STUCK_LIMIT) t3_link_new_epoch(link);
}

static int plain_command(t3_link *link, const wire_command *c, t3_command *cmd)
{
    /* SeqTracker (section 9): new within the window, old frames resync only after a run of
     * resync_frames consecutive sequence numbers. */
    uint8_t seq = c->nibble, delta;
    if (!link->plain_started) {
        link->plain_started = 1;
        link->plain_last = seq;
        link->plain_extended = 0;
        delta = 0;
    } else {
        delta = (uint8_t)(seq - link->plain_last);
        if (delta == 0) {
            link->plain_run = 0;
            link->counts.replays++;
            return 0;
        }
        if (delta <= T3_SEQ_WINDOW) {
            link->plain_run = 0;
            link->plain_last = seq;
            link->plain_extended += delta;
        } else {
            link->plain_run = (uint8_t)(link->plain_run &&
                                                seq == (uint8_t)(link->plain_run_seq + 1)
                                            ? link->plain_run + 1 : 1);
            link->plain_run_seq = seq;
            if (link->plain_run < T3_RESYNC_FRAMES) {
                link->counts.replays++;
                return 0;
            }
            link->plain_run = 0;
            link->plain_last = seq;
            link->plain_extended += 256;
            delta = 0;
        }
    }
    if (delta > 1) gap(&link->counts, (uint32_t)(delta - 1));
    link->counts.accepted++;
    cmd->counter = link->plain_extended;
    cmd->v = c->v;
    cmd->omega = c->omega;
    cmd->stop = c->stop;
    cmd->echo_tick = 0xFFFFFFFFUL;
    cmd->age_ticks = 0;
    return 1;
}

static int command(t3_link *link, const wire_command *c, t3_command *cmd)
{
    int32_t now = newest(link);
    uint8_t age, placeable;
    uint32_t counter, echo_tick;
    uint8_t sync = c->kind == T3_KIND_SYNC;
    if ((c->kind == T3_KIND_PLAIN) != !link->authenticate) {
        link->counts.auth_mismatch++;
        return 0;
    }
    if (c->kind == T3_KIND_PLAIN) return plain_command(link, c, cmd);
    if (c->kind == T3_KIND_HELLO) {
        /* Never moves the robot: only the counter to echo in the next ANNOUNCE. */
        if (spend(link) && mac_ok(link, 0, c->counter, 0, c)) {
            link->counts.hello++;
            if (c->counter > link->echo_counter) link->echo_counter = c->counter;
        }
        return 0;
    }
    /* A normal frame is placed only while the bridge cannot have used more than 15
     * counters since the last accept: at most one per tick for lost frames plus one per
     * frame received (stale, rejected and corrupted ones too), counted before this one. */
    placeable = link->have_last &&
                (uint32_t)now - link->last_tick + link->since_accept <= T3_PLACEMENT_TICKS;
    /* echo_tick: the newest tick <= now with the echoed low 4 bits. */
    age = (uint8_t)(((uint32_t)now - c->echo) & NIBBLE);
    if (now < 0 || age > now || age > T3_FRESHNESS_TICKS) {
        link->counts.stale++;                  /* no MAC is computed for a stale frame */
        received(link);
        return 0;
    }
    echo_tick = (uint32_t)now - age;
    if (sync) {
        counter = c->counter;
    } else if (!placeable) {
        link->counts.unsynced++;               /* waiting for a SYNC frame; no MAC computed */
        received(link);
        return 0;
    } else {
        uint8_t step = (uint8_t)((c->nibble - link->last) & NIBBLE);
        if (link->last > 0xFFFFFFFFUL - step) {
            received(link);
            return 0;                           /* beyond the counter's range */
        }
        counter = link->last + step;
    }
    /* The cheap checks passed: a MAC from this tick's budget, or dropped unchanged (not
     * counted as received for placement either: the state is as if it never came). */
    if (!spend(link)) return 0;
    received(link);
    if (!mac_ok(link, link->epoch, counter, echo_tick, c)) return 0;
    if (sync && counter > link->echo_counter) link->echo_counter = counter;
    if (link->have_last && counter <= link->last) {
        link->counts.replays++;
        if (sync) stuck_sync(link);
        return 0;
    }
    if (sync && link->have_last && counter - link->last > T3_SYNC_WINDOW) {
        link->counts.window_rejects++;
        stuck_sync(link);
        return 0;
    }
    if (sync) link->stuck = 0;
    if (link->have_last && counter - link->last > 1) gap(&link->counts, counter - link->last - 1);
    link->have_last = 1;
    link->last = counter;
    link->last_tick = (uint32_t)now;
    link->since_accept = 0;
    link->counts.accepted++;
    if (link->failsafe) {
        if (++link->fresh_run < T3_FAILSAFE_RESUME) {
            link->counts.failsafe_held++;
            return 0;
        }
        link->failsafe = 0;
    }
    cmd->counter = counter;
    cmd->v = cmd->omega = 0;
    if (!c->stop) {
        /* Verified, so decrypted: bytes 4 (counter mod 16) .. + 3 of block counter >> 4,
         * the block kept for the next commands. */
        xor_bytes(c->values, keystream(link->cmd_key, zero_nonce, counter >> 4,
                                       link->cmd_stream, &link->cmd_block,
                                       &link->have_cmd_stream) + 4 * (counter & 15), 4);
        cmd->v = (int16_t)get16(c->values);
        cmd->omega = (int16_t)get16(c->values + 2);
    }
    cmd->stop = c->stop;
    cmd->echo_tick = echo_tick;
    cmd->age_ticks = age;
    return 1;
}

/* A candidate that failed COBS, the CRC or the layout may have been a command whose counter
 * the bridge used: it counts towards the placement bound like a received frame (7.3). */
static void count_bad(t3_link *link, uint32_t *counter)
{
    (*counter)++;
    received(link);
}

/* One delimited candidate in link->buf[0..link->len): COBS, length, CRC, layout, rules. */
static int candidate(t3_link *link, t3_command *cmd)
{
    int n = t3_cobs_decode(link->buf, link->len, link->buf);
    wire_command c;
    if (n < 1 + T3_CRC_LEN) {
        count_bad(link, &link->counts.malformed);
        return 0;
    }
    n -= T3_CRC_LEN;
    if (t3_crc16(link->buf, (size_t)n) != get16(link->buf + n)) {
        count_bad(link, &link->counts.crc_errors);
        return 0;
    }
    /* A robot frame (telemetry, SEAL) on the command input is malformed here, as is any
     * other version, type or layout. */
    if ((link->buf[0] >> 6) != T3_VERSION || ((link->buf[0] >> 4) & 0x03) != T3_TYPE_COMMAND ||
        !parse_command(link->buf, (uint8_t)n, &c)) {
        count_bad(link, &link->counts.malformed);
        return 0;
    }
    return command(link, &c, cmd);
}

int t3_link_feed(t3_link *link, uint8_t byte, uint32_t now_ms, t3_command *cmd)
{
    link->counts.bytes_in++;
    if (link->failed) return 0;
    if (byte == 0) {
        /* A delimiter: decode what was buffered (runs of zeros: nothing buffered). */
        int accepted = !link->skipping && link->len > 0 && candidate(link, cmd);
        link->skipping = 0;
        link->len = 0;
        if (accepted) {
            link->have_cmd = 1;
            link->arrival_ms = now_ms;
            link->stop = cmd->stop;
            link->v = cmd->v;
            link->omega = cmd->omega;
        }
        return accepted;
    }
    if (link->skipping) return 0;
    if (link->len >= T3_BUFFER_CAP) {
        /* Over-long run: drop it and everything up to the next delimiter. */
        link->len = 0;
        link->skipping = 1;
        link->counts.overruns++;
        count_bad(link, &link->counts.malformed);
        return 0;
    }
    link->buf[link->len++] = byte;
    return 0;
}

/* -- the robot's link: watchdog and sending -------------------------------------------- */

uint8_t t3_link_drive(t3_link *link, uint32_t now_ms, int16_t *v, int16_t *omega)
{
    /* The age as an unsigned difference: right across the wrap of the millisecond clock,
     * and never fresh again (a signed age turns negative, fresh, after 2^31 ms). */
    uint32_t age = (uint32_t)(now_ms - link->arrival_ms);
    uint8_t moving = link->have_cmd && !link->stop && !link->failsafe && !link->failed;
    uint8_t timed_out = moving && age > (uint32_t)link->timeout_ms;
    uint8_t drive = moving && !timed_out;
    if (link->driving && timed_out) link->counts.watchdog_stops++;
    link->driving = drive;
    *v = drive ? link->v : 0;
    *omega = drive ? link->omega : 0;
    return drive;
}

static void status_payload(const t3_counts *c, uint8_t page, uint8_t payload[7])
{
    /* Pages 1-4 (section 5.6), every counter bit-inverted: small counts hold no zero. */
    uint32_t a, b, d, e;
    if (page == 1) {
        a = c->accepted, b = c->crc_errors, d = c->mac_errors, e = c->sequence_gaps;
    } else if (page == 2) {
        a = c->replays, b = c->stale, d = c->auth_mismatch, e = c->watchdog_stops;
    } else if (page == 3) {
        a = c->unsynced, b = c->window_rejects, d = c->malformed, e = c->failsafe_trips;
    } else {
        a = c->dropped, b = c->overruns, d = c->failsafe_held, e = c->hello;
    }
    put16(payload, (uint16_t)~a);
    put16(payload + 2, (uint16_t)~b);
    put16(payload + 4, (uint16_t)~d);
    payload[6] = (uint8_t)~e;
}

size_t t3_link_next_frame(t3_link *link, const t3_pose *pose, uint8_t *out)
{
    uint32_t tick = link->tick;
    size_t n;
    link->budget = T3_MAC_BUDGET;              /* a new tick */
    if (tick % T3_BLOCK_FRAMES == 0) {
        uint8_t raw[T3_SEAL_BODY + T3_MAC_LEN + T3_CRC_LEN], payload[7];
        uint8_t page = t3_seal_page(tick);
        if (page == 0) {
            put32(payload, link->epoch);
            put16(payload + 4, (uint16_t)(tick >> 8));
            payload[6] = (uint8_t)link->echo_counter;
        } else {
            status_payload(&link->counts, page, payload);
        }
        seal_head(raw, tick, payload, link->failsafe);
        n = seal_finish(link->authenticate ? &link->key : NULL, &link->seal, raw,
                        link->echo_counter, out);
        block_begin(link, tick + T3_BLOCK_FRAMES);
    } else {
        uint8_t raw[T3_TLM_BODY + T3_CRC_LEN];
        t3_telemetry_body((uint8_t)tick, pose, raw);
        if (link->authenticate) {
            /* Encrypt (the block kept for the next 7 frames), then hash what is sent. */
            uint8_t nonce[T3_CHACHA20_NONCE] = {0};
            put32(nonce, link->epoch);
            xor_bytes(raw + 2, keystream(link->tlm_key, nonce, tick >> 3, link->tlm_stream,
                                         &link->tlm_block, &link->have_tlm_stream) +
                                   8 * (tick & 7), 8);
            t3_sha256_update(&link->seal, raw, T3_TLM_BODY);
        }
        n = t3_frame(raw, T3_TLM_BODY, out);
    }
    if (++link->tick >= T3_TICK_LIMIT) t3_link_new_epoch(link);
    return n;
}
