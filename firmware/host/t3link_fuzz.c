/*
 * t3link_fuzz: a long random-input loop over the robot's link (and a libFuzzer entry point
 * when built with clang -fsanitize=fuzzer -DT3_LIBFUZZER).
 *
 * Each round runs one robot link (a fresh epoch) for up to 300 ticks.  Per tick it sends
 * its frame, and receives a mix of genuine commands (made here with the key, echoing a
 * recent tick, SYNC first and every 16th, as the bridge does), replays of older genuine
 * frames, genuine frames with flipped bits or cut short, forged MACs, random bytes with
 * zeros, long zero-free runs past the buffer cap, and random headers behind a valid CRC.
 * Checked after every byte, so that a sanitizer build (ASan/UBSan) sees every path:
 *   - the buffer never holds more than T3_BUFFER_CAP bytes;
 *   - a command the link returns is one the genuine sender made, with its values and the
 *     tick it echoed, at most T3_FRESHNESS_TICKS old, its counter above every counter
 *     returned before, and never while the fail-safe is latched;
 *   - the counters add up: in every epoch, accepted >= the commands returned in it (the
 *     link's counters restart with each epoch, so the sum is taken per epoch);
 *   - per tick, the link's command through the drive's acceleration limits (t3_drive, the
 *     limits varied by round, none in a quarter of them, a hard stop now and then while
 *     not driving): no applied speed moves more than its step from the tick before, and
 *     without a limit the command passes unchanged.
 *
 *   t3link_fuzz ROUNDS SEED   -> "rounds=... bytes=... returned=... genuine=... epochs=..."
 * and exits 1 with a message on the first violated invariant.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "t3link.h"

#define MAX_COUNTER 4096

static const uint8_t link_key[32] = {0,  1,  2,  3,  4,  5,  6,  7,  8,  9,  10,
                                     11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21,
                                     22, 23, 24, 25, 26, 27, 28, 29, 30, 31};
static t3_hmac_key mac_key;
static int16_t sent_v[MAX_COUNTER + 1], sent_w[MAX_COUNTER + 1];
static uint8_t sent_stop[MAX_COUNTER + 1];
static uint32_t sent_echo[MAX_COUNTER + 1];
static unsigned long total_bytes, total_returned, total_genuine, total_epochs;
static uint32_t rng_state = 1;
static uint32_t epoch_counter;

static uint32_t rnd(void)
{
    /* xorshift32: reproducible from the seed, no libc state. */
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 17;
    rng_state ^= rng_state << 5;
    return rng_state;
}

static uint32_t next_epoch(void *ctx, uint16_t sub)
{
    (void)ctx;
    (void)sub;
    return ++epoch_counter * 2654435761UL | 1;
}

static void fail(const char *what, unsigned long round)
{
    fprintf(stderr, "t3link_fuzz: invariant violated in round %lu: %s\n", round, what);
    exit(1);
}

/* The drive after the link for one tick; check that it kept its limits. */
static void drive_tick(t3_link *link, t3_drive *drive, int step, unsigned long round)
{
    int16_t vc, wc;
    double v, w, v0, w0;
    uint8_t driving = t3_link_drive(link, 0, &vc, &wc);
    if (!driving && step % 37 == 0) t3_drive_hard_stop(drive);
    v0 = drive->v;
    w0 = drive->omega;
    v = vc * 0.001;
    w = wc * 0.001;
    t3_drive_limit(drive, &v, &w);
    if ((drive->step_v > 0.0 && fabs(v - v0) > drive->step_v + T3_DRIVE_TOLERANCE) ||
        (drive->step_omega > 0.0 && fabs(w - w0) > drive->step_omega + T3_DRIVE_TOLERANCE))
        fail("drive: an applied speed moved beyond its step", round);
    if ((drive->step_v == 0.0 && v != vc * 0.001) ||
        (drive->step_omega == 0.0 && w != wc * 0.001))
        fail("drive: a speed without a limit was changed", round);
    if (drive->v != v || drive->omega != w) fail("drive: the applied speeds were not kept", round);
}

/* Feed bytes; check the invariants after each. */
static void feed(t3_link *link, const uint8_t *p, size_t n, uint32_t *highest,
                 unsigned long *returned, unsigned long round)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        t3_command cmd;
        uint32_t epoch = link->epoch;
        int got = t3_link_feed(link, p[i], 0, &cmd);
        if (link->len > T3_BUFFER_CAP) fail("buffer above its cap", round);
        if (link->epoch != epoch) *returned = 0;      /* the stuck rule: counters restart */
        if (!got) continue;
        ++*returned;
        ++total_returned;
        if (link->counts.accepted < *returned)
            fail("accepted below the commands returned in this epoch", round);
        if (cmd.counter == 0 || cmd.counter > MAX_COUNTER || cmd.counter <= *highest)
            fail("returned a counter the sender never used, or not above the last", round);
        if (cmd.v != sent_v[cmd.counter] || cmd.omega != sent_w[cmd.counter] ||
            cmd.stop != sent_stop[cmd.counter] || cmd.echo_tick != sent_echo[cmd.counter])
            fail("returned values the sender did not send", round);
        if (cmd.age_ticks > T3_FRESHNESS_TICKS || link->tick - 1 - cmd.echo_tick != cmd.age_ticks)
            fail("returned a stale command", round);
        if (link->failsafe) fail("returned a command while the fail-safe is latched", round);
        *highest = cmd.counter;
    }
    total_bytes += n;
}

static void round_of(unsigned long round)
{
    static t3_link link;
    static uint8_t frames[64][T3_WIRE_MAX + 4];
    static size_t lengths[64];
    uint32_t counter = 0, highest = 0, epoch;
    unsigned long returned = 0;
    int made = 0, step, resync = 1;
    t3_drive drive;
    t3_link_init(&link, link_key, sizeof link_key, 1, 0, next_epoch, NULL, 200);
    t3_drive_init(&drive, (double)(round % 4) * 0.5, (double)(round % 3) * 2.5, 0.02);
    epoch = link.epoch;
    for (step = 0; step < 300 && counter < MAX_COUNTER; ++step) {
        uint8_t out[T3_WIRE_MAX], buf[80];
        t3_pose pose = {0, 0, 0, 0, 0, 0};
        size_t n = 0, k;
        uint32_t kind = rnd() % 10;
        t3_link_next_frame(&link, &pose, out);
        if (link.epoch != epoch) {
            /* The stuck rule (three authentic fresh SYNC frames that do not fit: here
             * replays of a recent genuine SYNC) started a new epoch; the genuine sender
             * follows, as the bridge does through HELLO / ANNOUNCE. */
            epoch = link.epoch;
            ++total_epochs;
            resync = 1;
        }
        if (kind <= 3) {
            /* A genuine frame, echoing a tick 0..3 old, SYNC first and every 16th. */
            int16_t v = (int16_t)(rnd() % 2001) - 1000, w = (int16_t)(rnd() % 2001) - 1000;
            uint8_t stop = rnd() % 10 == 0;
            uint32_t lag = rnd() % 4, now = link.tick - 1;
            uint32_t echo = now >= lag ? now - lag : 0;
            ++counter;
            sent_v[counter] = stop ? 0 : v;
            sent_w[counter] = stop ? 0 : w;
            sent_stop[counter] = stop;
            sent_echo[counter] = echo;
            n = t3_encode_command(resync || (counter - 1) % 16 == 0 ? T3_KIND_SYNC
                                                                    : T3_KIND_NORMAL,
                                  counter, epoch, echo, v, w, stop, &mac_key, 0, buf);
            resync = 0;
            memcpy(frames[made % 64], buf, n);
            lengths[made % 64] = n;
            ++made;
            ++total_genuine;
        } else if (kind == 4 && made) {
            /* Replay an older genuine frame unchanged. */
            int which = (int)(rnd() % (uint32_t)(made < 64 ? made : 64));
            n = lengths[which];
            memcpy(buf, frames[which], n);
        } else if (kind == 5 && made) {
            /* A genuine frame with 1..3 flipped bits, or cut short. */
            int which = (int)(rnd() % (uint32_t)(made < 64 ? made : 64));
            n = lengths[which];
            memcpy(buf, frames[which], n);
            if (rnd() % 2) {
                for (k = 1 + rnd() % 3; k > 0; --k) buf[rnd() % n] ^= (uint8_t)(1u << (rnd() % 8));
            } else {
                n = 1 + rnd() % (n - 1);
            }
        } else if (kind == 6) {
            /* Random bytes, sometimes long non-zero runs past the cap. */
            n = 1 + rnd() % (sizeof buf - 1);
            for (k = 0; k < n; ++k) buf[k] = (uint8_t)(rnd() % 4 ? (1 + rnd() % 255) : rnd());
        } else if (kind == 7) {
            n = 1 + rnd() % 4;
            memset(buf, 0, n);
        } else {
            /* Random header and length behind a valid CRC (every layout check), or a
             * well-formed command with a random MAC (a forgery). */
            uint8_t raw[40];
            size_t m = 1 + rnd() % 30;
            for (k = 0; k < m + 2; ++k) raw[k] = (uint8_t)rnd();
            if (kind == 9) {
                m = 10;
                raw[0] = (uint8_t)(T3_VERSION << 6 | T3_FLAG_AUTH);
                raw[1] = (uint8_t)(((counter + 1) & 15) << 4 | ((link.tick - 1) & 15));
            }
            n = t3_frame(raw, m, buf);
        }
        feed(&link, buf, n, &highest, &returned, round);
        drive_tick(&link, &drive, step, round);
    }
    if (link.counts.accepted < returned) fail("accepted below the commands returned", round);
}

#ifdef T3_LIBFUZZER
int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static t3_link link;
    uint32_t highest = 0;
    unsigned long returned = 0;
    size_t at;
    t3_hmac_init(&mac_key, link_key, sizeof link_key);
    t3_link_init(&link, link_key, sizeof link_key, 1, 0, next_epoch, NULL, 200);
    for (at = 0; at < size; at += 16) {
        uint8_t out[T3_WIRE_MAX];
        t3_pose pose = {0, 0, 0, 0, 0, 0};
        t3_link_next_frame(&link, &pose, out);
        feed(&link, data + at, size - at < 16 ? size - at : 16, &highest, &returned, 0);
    }
    /* Nothing the fuzzer makes carries a valid MAC (no genuine sender here). */
    if (returned) fail("returned a frame nobody with the key made", 0);
    return 0;
}
#else
int main(int argc, char **argv)
{
    unsigned long rounds, round;
    if (argc != 3) {
        fprintf(stderr, "usage: t3link_fuzz ROUNDS SEED\n");
        return 2;
    }
    rounds = strtoul(argv[1], NULL, 10);
    /* Every seed its own stream (seed | 1 made seeds 2k and 2k + 1 the same): a
     * multiplicative hash of the seed, never the fixed point 0 of xorshift. */
    rng_state = (uint32_t)(strtoul(argv[2], NULL, 10) * 2654435761UL) ^ 0x6D2B79F5UL;
    if (rng_state == 0) rng_state = 1;
    t3_hmac_init(&mac_key, link_key, sizeof link_key);
    for (round = 0; round < rounds; ++round) round_of(round);
    printf("rounds=%lu bytes=%lu returned=%lu genuine=%lu epochs=%lu\n", rounds,
           total_bytes, total_returned, total_genuine, total_epochs);
    return 0;
}
#endif
