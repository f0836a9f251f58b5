/*
 * t3link_fuzz: a long random-input loop over the t3link receiver (and a libFuzzer entry
 * point when built with clang -fsanitize=fuzzer -DT3_LIBFUZZER).
 *
 * Each round feeds one receiver a stream that mixes random bytes, runs of zeros, genuine
 * authenticated commands (made here with the link key), and those commands mutated (bit
 * flips, truncation, splices, replays of older ones).  Invariants checked after every
 * byte, so that a sanitizer build (ASan/UBSan) sees every path:
 *   - the buffer never holds more than T3_BUFFER_CAP bytes;
 *   - an accepted command is one the genuine sender made, with its values, and its
 *     counter is above every counter accepted before (no replay, no forgery);
 *   - frames_ok counts exactly the accepted commands.
 *
 *   t3link_fuzz ROUNDS SEED   -> prints "rounds=... bytes=... accepted=... genuine=..."
 * and exits 1 with a message on the first violated invariant.
 */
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
static unsigned long total_bytes, total_accepted, total_genuine;

static uint32_t rng_state = 1;

static uint32_t rnd(void)
{
    /* xorshift32: reproducible from the seed, no libc state. */
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 17;
    rng_state ^= rng_state << 5;
    return rng_state;
}

/* A genuine command frame, as the bridge's encoder makes it (SYNC every 25). */
static size_t genuine(uint32_t counter, int16_t v, int16_t w, int stop, uint8_t *out)
{
    return t3_encode_command(counter, (counter - 1) % 25 == 0, v, w, (uint8_t)stop, &mac_key,
                             out);
}

static void fail(const char *what, unsigned long round)
{
    fprintf(stderr, "t3link_fuzz: invariant violated in round %lu: %s\n", round, what);
    exit(1);
}

/* Feed bytes; check the invariants after each. */
static void feed(t3_rx *rx, const uint8_t *p, size_t n, uint32_t *highest,
                 unsigned long *accepted, unsigned long round)
{
    size_t i;
    for (i = 0; i < n; ++i) {
        t3_command cmd;
        int got = t3_rx_byte(rx, p[i], &cmd);
        if (rx->len > T3_BUFFER_CAP) fail("buffer above its cap", round);
        if (!got) continue;
        ++*accepted;
        if (cmd.counter == 0 || cmd.counter > MAX_COUNTER || !cmd.authenticated)
            fail("accepted a counter the sender never used", round);
        if (cmd.counter <= *highest) fail("accepted a replay", round);
        if (cmd.v != sent_v[cmd.counter] || cmd.omega != sent_w[cmd.counter] ||
            cmd.stop != sent_stop[cmd.counter])
            fail("accepted values the sender did not send", round);
        *highest = cmd.counter;
    }
    total_bytes += n;
}

static void round_of(unsigned long round)
{
    static t3_rx rx;
    static uint8_t frames[64][T3_WIRE_MAX + 4];
    static size_t lengths[64];
    uint32_t counter = 0, highest = 0;
    unsigned long accepted = 0;
    int made = 0, step;
    t3_rx_init(&rx, link_key, sizeof link_key, 1, 0);
    for (step = 0; step < 200 && counter < MAX_COUNTER; ++step) {
        uint8_t buf[80];
        size_t n = 0, k;
        uint32_t kind = rnd() % 8;
        if (kind <= 2) {
            /* A genuine frame (SYNC every 25, as the bridge), remembered for replays. */
            int16_t v = (int16_t)(rnd() % 2001) - 1000, w = (int16_t)(rnd() % 2001) - 1000;
            int stop = rnd() % 10 == 0;
            ++counter;
            sent_v[counter] = stop ? 0 : v;
            sent_w[counter] = stop ? 0 : w;
            sent_stop[counter] = (uint8_t)stop;
            n = genuine(counter, v, w, stop, buf);
            memcpy(frames[made % 64], buf, n);
            lengths[made % 64] = n;
            ++made;
            ++total_genuine;
        } else if (kind == 3 && made) {
            /* Replay an older genuine frame unchanged. */
            int which = (int)(rnd() % (uint32_t)(made < 64 ? made : 64));
            n = lengths[which];
            memcpy(buf, frames[which], n);
        } else if (kind == 4 && made) {
            /* A genuine frame with 1..3 flipped bits, or cut short. */
            int which = (int)(rnd() % (uint32_t)(made < 64 ? made : 64));
            n = lengths[which];
            memcpy(buf, frames[which], n);
            if (rnd() % 2) {
                for (k = 1 + rnd() % 3; k > 0; --k) buf[rnd() % n] ^= (uint8_t)(1u << (rnd() % 8));
            } else {
                n = 1 + rnd() % (n - 1);
            }
        } else if (kind == 5) {
            /* Random bytes, sometimes long non-zero runs past the cap. */
            n = 1 + rnd() % (sizeof buf - 1);
            for (k = 0; k < n; ++k) buf[k] = (uint8_t)(rnd() % 4 ? (1 + rnd() % 255) : rnd());
        } else if (kind == 6) {
            n = 1 + rnd() % 4;
            memset(buf, 0, n);
        } else {
            /* Random header and length behind a valid CRC: every layout check. */
            uint8_t raw[40];
            size_t m = 1 + rnd() % 30;
            uint16_t crc;
            for (k = 0; k < m; ++k) raw[k] = (uint8_t)rnd();
            crc = t3_crc16(raw, m);
            raw[m] = (uint8_t)crc;
            raw[m + 1] = (uint8_t)(crc >> 8);
            n = t3_frame(raw, m + 2, buf);
        }
        feed(&rx, buf, n, &highest, &accepted, round);
    }
    if (rx.stats.frames_ok != accepted) fail("frames_ok differs from the accepted count", round);
    total_accepted += accepted;
}

#ifdef T3_LIBFUZZER
int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static t3_rx rx;
    uint32_t highest = 0;
    unsigned long accepted = 0;
    t3_hmac_init(&mac_key, link_key, sizeof link_key);
    t3_rx_init(&rx, link_key, sizeof link_key, 1, 0);
    feed(&rx, data, size, &highest, &accepted, 0);
    /* Nothing the fuzzer makes carries a valid MAC (no genuine sender here). */
    if (accepted) fail("accepted a frame nobody with the key made", 0);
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
    rng_state = (uint32_t)strtoul(argv[2], NULL, 10) | 1u;
    t3_hmac_init(&mac_key, link_key, sizeof link_key);
    for (round = 0; round < rounds; ++round) round_of(round);
    printf("rounds=%lu bytes=%lu accepted=%lu genuine=%lu\n", rounds, total_bytes,
           total_accepted, total_genuine);
    return 0;
}
#endif
