/* t3link: the robot's side of the radio link, see t3link.h and docs/protocol.md. */
#include "t3link.h"

#include <math.h>
#include <string.h>

#ifdef __AVR__
#include <util/crc16.h>
#endif

#define HEADER(type, flags) ((uint8_t)((T3_VERSION << 6) | ((type) << 4) | (flags)))
#define CMD_BODY 6
#define CMD_SYNC_BODY 9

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

size_t t3_frame(const uint8_t *raw, size_t len, uint8_t *out)
{
    size_t n;
    out[0] = 0;
    n = t3_cobs_encode(raw, len, out + 1);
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

/* Append the CRC to raw[0..len) and frame it. */
static size_t finish(uint8_t *raw, size_t len, uint8_t *out)
{
    put16(raw + len, t3_crc16(raw, len));
    return t3_frame(raw, len + T3_CRC_LEN, out);
}

/* -- receive side --------------------------------------------------------------------- */

int t3_rx_init(t3_rx *rx, const uint8_t *key, size_t key_len, uint8_t authenticate,
               uint32_t last_counter)
{
    memset(rx, 0, sizeof *rx);
    if (authenticate) {
        if (key == NULL || key_len < T3_KEY_MIN || key_len > T3_KEY_MAX) return -1;
        t3_hmac_init(&rx->key, key, key_len);
    } else if (key != NULL) {
        return -1;
    }
    rx->authenticate = authenticate ? 1 : 0;
    rx->last_counter = last_counter;
    return 0;
}

/* The MAC of docs/protocol.md 6.1: HMAC-SHA256(key, counter_le32 || body), 32 bytes. */
static void mac_of(const t3_hmac_key *key, uint32_t counter, const uint8_t *body,
                   uint8_t len, uint8_t mac[T3_SHA256_DIGEST])
{
    uint8_t le[4];
    t3_sha256 ctx;
    put32(le, counter);
    t3_hmac_begin(key, &ctx);
    t3_sha256_update(&ctx, le, 4);
    t3_sha256_update(&ctx, body, len);
    t3_hmac_end(key, &ctx, mac);
}

static int mac_ok(const t3_rx *rx, uint32_t counter, const uint8_t *body, uint8_t len,
                  const uint8_t *tag)
{
    uint8_t mac[T3_SHA256_DIGEST];
    mac_of(&rx->key, counter, body, len, mac);
    return t3_equal(mac, tag, T3_MAC_LEN);   /* the first 4 bytes are the MAC */
}

size_t t3_encode_command(uint32_t counter, uint8_t sync, int16_t v, int16_t omega,
                         uint8_t stop, const t3_hmac_key *key, uint8_t *out)
{
    uint8_t raw[CMD_SYNC_BODY + T3_MAC_LEN + T3_CRC_LEN];
    uint8_t n;
    sync = key != NULL && sync;
    raw[0] = HEADER(T3_TYPE_COMMAND, (stop ? T3_FLAG_STOP : 0) | (key ? T3_FLAG_AUTH : 0) |
                                         (sync ? T3_FLAG_SYNC : 0));
    if (sync) put32(raw + 1, counter);
    else raw[1] = (uint8_t)counter;
    n = sync ? CMD_SYNC_BODY : CMD_BODY;
    put16(raw + n - 4, stop ? 0 : (uint16_t)v);
    put16(raw + n - 2, stop ? 0 : (uint16_t)omega);
    if (key) {
        uint8_t mac[T3_SHA256_DIGEST];
        mac_of(key, counter, raw, n, mac);
        memcpy(raw + n, mac, T3_MAC_LEN);
        n += T3_MAC_LEN;
    }
    return finish(raw, n, out);
}

static void gap(t3_stats *s, uint32_t skipped)
{
    s->sequence_gaps++;
    s->frames_lost += skipped;
    if (skipped > s->largest_gap) s->largest_gap = skipped;
}

static void advance(t3_rx *rx, uint32_t counter)
{
    if (rx->counter_synced && counter - rx->last_counter > 1)
        gap(&rx->stats, counter - rx->last_counter - 1);
    rx->counter_synced = 1;
    rx->last_counter = counter;
}

/* docs/protocol.md 6.3: the verified fresh counter of an authenticated command, or 0. */
static uint32_t authentic_counter(t3_rx *rx, const uint8_t *body, uint8_t body_len,
                                  const uint8_t *tag, uint8_t seq, const uint32_t *full)
{
    uint32_t last = rx->last_counter;
    uint8_t delta, back;
    if (full) {
        if (!mac_ok(rx, *full, body, body_len, tag)) {
            rx->stats.mac_errors++;
            return 0;
        }
        if (*full <= last) {
            rx->stats.replays++;
            return 0;
        }
        advance(rx, *full);
        return *full;
    }
    delta = (uint8_t)(seq - (uint8_t)last);
    if (delta >= 1 && delta <= T3_REPLAY_WINDOW && delta <= 0xFFFFFFFFUL - last &&
        mac_ok(rx, last + delta, body, body_len, tag)) {
        advance(rx, last + delta);
        return last + delta;
    }
    /* The most recent counter <= last with this low byte: an authentic one is a replay. */
    back = (uint8_t)((uint8_t)last - seq);
    if (last > back && mac_ok(rx, last - back, body, body_len, tag))
        rx->stats.replays++;
    else
        rx->stats.mac_errors++;
    return 0;
}

/* docs/protocol.md 7: freshness of an unauthenticated 8-bit sequence. */
static int fresh(t3_rx *rx, t3_seq_tracker *t, uint8_t seq)
{
    uint8_t delta;
    if (!t->started) {
        t->started = 1;
        t->last = seq;
        t->extended = seq;
        return 1;
    }
    delta = (uint8_t)(seq - t->last);
    if (delta >= 1 && delta <= T3_REPLAY_WINDOW) {
        if (delta > 1) gap(&rx->stats, (uint32_t)(delta - 1));
    } else if (delta != 0 && t->stale_run + 1 >= T3_RESYNC_FRAMES) {
        rx->stats.resyncs++;
    } else {
        if (delta != 0) t->stale_run++;
        rx->stats.replays++;
        return 0;
    }
    t->stale_run = 0;
    t->last = seq;
    t->extended += delta;
    return 1;
}

static int command(t3_rx *rx, const uint8_t *p, uint8_t n, t3_command *cmd)
{
    uint8_t header = p[0];
    uint8_t auth = (header & T3_FLAG_AUTH) != 0, sync = (header & T3_FLAG_SYNC) != 0;
    uint8_t body_len = sync ? CMD_SYNC_BODY : CMD_BODY;
    uint32_t counter;
    const uint8_t *values;
    if ((header & 0x01) || (sync && !auth) || n != body_len + (auth ? T3_MAC_LEN : 0)) {
        rx->stats.malformed++;
        return 0;
    }
    if (auth != rx->authenticate) {
        rx->stats.auth_mismatch++;
        return 0;
    }
    cmd->seq = p[1];
    values = p + body_len - 4;
    if (auth) {
        uint32_t full = get32(p + 1);
        counter = authentic_counter(rx, p, body_len, p + body_len, p[1], sync ? &full : NULL);
        if (counter == 0) return 0;
    } else {
        if (!fresh(rx, &rx->plain, p[1])) return 0;
        counter = rx->plain.extended;
    }
    cmd->counter = counter;
    cmd->stop = (header & T3_FLAG_STOP) != 0;
    cmd->authenticated = auth;
    cmd->v = cmd->stop ? 0 : (int16_t)get16(values);
    cmd->omega = cmd->stop ? 0 : (int16_t)get16(values + 2);
    return 1;
}

/* One delimited candidate in rx->buf[0..rx->len). */
static int candidate(t3_rx *rx, t3_command *cmd)
{
    int n = t3_cobs_decode(rx->buf, rx->len, rx->buf);
    uint8_t type;
    if (n < 1 + T3_CRC_LEN) {
        rx->stats.malformed++;
        return 0;
    }
    n -= T3_CRC_LEN;
    if (t3_crc16(rx->buf, (size_t)n) != get16(rx->buf + n)) {
        rx->stats.crc_errors++;
        return 0;
    }
    type = (rx->buf[0] >> 4) & 0x03;
    if ((rx->buf[0] >> 6) != T3_VERSION || type > T3_TYPE_STATUS) {
        rx->stats.malformed++;
        return 0;
    }
    if (type != T3_TYPE_COMMAND) {
        rx->stats.foreign++;
        return 0;
    }
    if (!command(rx, rx->buf, (uint8_t)n, cmd)) return 0;
    rx->stats.frames_ok++;
    return 1;
}

int t3_rx_byte(t3_rx *rx, uint8_t byte, t3_command *cmd)
{
    int accepted = 0;
    rx->stats.bytes_in++;
    if (byte == 0) {
        /* A delimiter: decode what was buffered (runs of zeros: nothing buffered). */
        if (!rx->skipping && rx->len > 0) accepted = candidate(rx, cmd);
        rx->skipping = 0;
        rx->len = 0;
        return accepted;
    }
    if (rx->skipping) return 0;
    if (rx->len >= T3_BUFFER_CAP) {
        /* Over-long run: drop it and everything up to the next delimiter. */
        rx->len = 0;
        rx->skipping = 1;
        rx->stats.overruns++;
        rx->stats.malformed++;
        return 0;
    }
    rx->buf[rx->len++] = byte;
    return 0;
}

/* -- transmit side -------------------------------------------------------------------- */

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

size_t t3_encode_telemetry(uint8_t seq, const t3_pose *pose, uint8_t *out)
{
    uint8_t raw[T3_TLM_BODY + T3_CRC_LEN];
    raw[0] = HEADER(T3_TYPE_TELEMETRY, pose->saturated ? T3_FLAG_SATURATED : 0);
    raw[1] = seq;
    put16(raw + 2, (uint16_t)pose->x);
    put16(raw + 4, (uint16_t)pose->y);
    put16(raw + 6, (uint16_t)pose->theta);
    raw[8] = (uint8_t)pose->v;
    raw[9] = (uint8_t)pose->omega;
    return finish(raw, T3_TLM_BODY, out);
}

size_t t3_encode_status(uint8_t seq, const t3_status *s, uint8_t *out)
{
    /* Every counter bit-inverted (docs/protocol.md 5.6): small counts hold no zero byte. */
    uint8_t raw[T3_STATUS_BODY + T3_CRC_LEN];
    raw[0] = HEADER(T3_TYPE_STATUS, 0);
    raw[1] = seq;
    put16(raw + 2, (uint16_t)~s->accepted);
    put16(raw + 4, (uint16_t)~s->crc_errors);
    put16(raw + 6, (uint16_t)~s->mac_errors);
    put16(raw + 8, (uint16_t)~s->replays);
    put16(raw + 10, (uint16_t)~s->auth_mismatch);
    raw[12] = (uint8_t)~s->sequence_gaps;
    raw[13] = (uint8_t)~s->watchdog_stops;
    return finish(raw, T3_STATUS_BODY, out);
}

/* -- watchdog ------------------------------------------------------------------------- */

void t3_watchdog_init(t3_watchdog *wd, uint16_t timeout_ms)
{
    memset(wd, 0, sizeof *wd);
    wd->timeout_ms = timeout_ms;
}

void t3_watchdog_command(t3_watchdog *wd, const t3_command *cmd, uint32_t now_ms)
{
    wd->have = 1;
    wd->arrival_ms = now_ms;
    wd->stop = cmd->stop;
    wd->v = cmd->v;
    wd->omega = cmd->omega;
}

uint8_t t3_watchdog_step(t3_watchdog *wd, uint32_t now_ms, int16_t *v, int16_t *omega)
{
    /* The age as a signed difference: correct across the wrap of a millisecond clock, and
     * a command that arrived after the instant asked about (a step processed late) is
     * fresh, not 49 days old. */
    int32_t age = (int32_t)(now_ms - wd->arrival_ms);
    uint8_t timed_out = wd->have && !wd->stop && age > (int32_t)wd->timeout_ms;
    uint8_t drive = wd->have && !wd->stop && !timed_out;
    if (wd->driving && !drive) {
        wd->stops++;
        wd->watchdog_stops += timed_out;
    }
    wd->driving = drive;
    *v = drive ? wd->v : 0;
    *omega = drive ? wd->omega : 0;
    return drive;
}

/* -- the robot's link ----------------------------------------------------------------- */

int t3_link_init(t3_link *link, const uint8_t *key, size_t key_len, uint8_t authenticate,
                 uint32_t last_counter, uint16_t timeout_ms)
{
    memset(link, 0, sizeof *link);
    t3_watchdog_init(&link->wd, timeout_ms);
    return t3_rx_init(&link->rx, key, key_len, authenticate, last_counter);
}

int t3_link_feed(t3_link *link, uint8_t byte, uint32_t now_ms, t3_command *cmd)
{
    if (!t3_rx_byte(&link->rx, byte, cmd)) return 0;
    t3_watchdog_command(&link->wd, cmd, now_ms);
    return 1;
}

uint8_t t3_link_drive(t3_link *link, uint32_t now_ms, int16_t *v, int16_t *omega)
{
    return t3_watchdog_step(&link->wd, now_ms, v, omega);
}

void t3_link_status(const t3_link *link, t3_status *s)
{
    const t3_stats *r = &link->rx.stats;
    s->accepted = r->frames_ok;
    s->crc_errors = r->crc_errors;
    s->mac_errors = r->mac_errors;
    s->replays = r->replays;
    s->auth_mismatch = r->auth_mismatch;
    s->sequence_gaps = r->sequence_gaps;
    s->watchdog_stops = link->wd.watchdog_stops;
}

size_t t3_link_next_frame(t3_link *link, const t3_pose *pose, uint8_t *out)
{
    size_t n;
    if (link->frames % T3_STATUS_EVERY == T3_STATUS_EVERY - 1) {
        t3_status s;
        t3_link_status(link, &s);
        n = t3_encode_status(link->seq, &s, out);
    } else {
        n = t3_encode_telemetry(link->seq, pose, out);
    }
    link->seq++;
    link->frames = (uint16_t)((link->frames + 1) % T3_STATUS_EVERY);
    return n;
}
