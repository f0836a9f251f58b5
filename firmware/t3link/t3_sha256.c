/* SHA-256 and HMAC-SHA256, see t3_sha256.h. */
#include "t3_sha256.h"

#include <string.h>

#ifdef __AVR__
#include <avr/pgmspace.h>
#define T3_K_STORAGE PROGMEM
#define T3_K(i) pgm_read_dword(&k_rounds[i])
#else
#define T3_K_STORAGE
#define T3_K(i) (k_rounds[i])
#endif

/* FIPS 180-4 section 4.2.2: the first 32 bits of the fractional parts of the cube roots
 * of the first 64 primes. */
static const uint32_t k_rounds[64] T3_K_STORAGE = {
    0x428a2f98UL, 0x71374491UL, 0xb5c0fbcfUL, 0xe9b5dba5UL, 0x3956c25bUL, 0x59f111f1UL,
    0x923f82a4UL, 0xab1c5ed5UL, 0xd807aa98UL, 0x12835b01UL, 0x243185beUL, 0x550c7dc3UL,
    0x72be5d74UL, 0x80deb1feUL, 0x9bdc06a7UL, 0xc19bf174UL, 0xe49b69c1UL, 0xefbe4786UL,
    0x0fc19dc6UL, 0x240ca1ccUL, 0x2de92c6fUL, 0x4a7484aaUL, 0x5cb0a9dcUL, 0x76f988daUL,
    0x983e5152UL, 0xa831c66dUL, 0xb00327c8UL, 0xbf597fc7UL, 0xc6e00bf3UL, 0xd5a79147UL,
    0x06ca6351UL, 0x14292967UL, 0x27b70a85UL, 0x2e1b2138UL, 0x4d2c6dfcUL, 0x53380d13UL,
    0x650a7354UL, 0x766a0abbUL, 0x81c2c92eUL, 0x92722c85UL, 0xa2bfe8a1UL, 0xa81a664bUL,
    0xc24b8b70UL, 0xc76c51a3UL, 0xd192e819UL, 0xd6990624UL, 0xf40e3585UL, 0x106aa070UL,
    0x19a4c116UL, 0x1e376c08UL, 0x2748774cUL, 0x34b0bcb5UL, 0x391c0cb3UL, 0x4ed8aa4aUL,
    0x5b9cca4fUL, 0x682e6ff3UL, 0x748f82eeUL, 0x78a5636fUL, 0x84c87814UL, 0x8cc70208UL,
    0x90befffaUL, 0xa4506cebUL, 0xbef9a3f7UL, 0xc67178f2UL};

/* Section 5.3.3: the initial hash value. */
static const uint32_t h_initial[8] = {0x6a09e667UL, 0xbb67ae85UL, 0x3c6ef372UL,
                                      0xa54ff53aUL, 0x510e527fUL, 0x9b05688cUL,
                                      0x1f83d9abUL, 0x5be0cd19UL};

static uint32_t rotr(uint32_t x, uint8_t n) { return (x >> n) | (x << (32 - n)); }

static void compress(uint32_t h[8], const uint8_t block[T3_SHA256_BLOCK])
{
    uint32_t w[16];
    uint32_t s[8];
    uint8_t i;
    for (i = 0; i < 16; ++i) {
        w[i] = ((uint32_t)block[4 * i] << 24) | ((uint32_t)block[4 * i + 1] << 16) |
               ((uint32_t)block[4 * i + 2] << 8) | (uint32_t)block[4 * i + 3];
    }
    memcpy(s, h, sizeof s);
    for (i = 0; i < 64; ++i) {
        uint32_t t1, t2;
        if (i >= 16) {
            /* W[t] = s1(W[t-2]) + W[t-7] + s0(W[t-15]) + W[t-16], kept modulo 16. */
            uint32_t a = w[(i - 15) & 15], b = w[(i - 2) & 15];
            w[i & 15] += (rotr(b, 17) ^ rotr(b, 19) ^ (b >> 10)) + w[(i - 7) & 15] +
                         (rotr(a, 7) ^ rotr(a, 18) ^ (a >> 3));
        }
        t1 = s[7] + (rotr(s[4], 6) ^ rotr(s[4], 11) ^ rotr(s[4], 25)) +
             ((s[4] & s[5]) ^ (~s[4] & s[6])) + T3_K(i) + w[i & 15];
        t2 = (rotr(s[0], 2) ^ rotr(s[0], 13) ^ rotr(s[0], 22)) +
             ((s[0] & s[1]) ^ (s[0] & s[2]) ^ (s[1] & s[2]));
        memmove(&s[1], &s[0], 7 * sizeof s[0]);
        s[4] += t1;
        s[0] = t1 + t2;
    }
    for (i = 0; i < 8; ++i) h[i] += s[i];
}

void t3_sha256_init(t3_sha256 *ctx)
{
    memcpy(ctx->h, h_initial, sizeof ctx->h);
    ctx->bytes = 0;
    ctx->fill = 0;
}

void t3_sha256_update(t3_sha256 *ctx, const uint8_t *data, size_t len)
{
    while (len > 0) {
        size_t take = T3_SHA256_BLOCK - ctx->fill;
        if (take > len) take = len;
        memcpy(ctx->buf + ctx->fill, data, take);
        ctx->fill = (uint8_t)(ctx->fill + take);
        ctx->bytes += (uint32_t)take;
        data += take;
        len -= take;
        if (ctx->fill == T3_SHA256_BLOCK) {
            compress(ctx->h, ctx->buf);
            ctx->fill = 0;
        }
    }
}

void t3_sha256_final(t3_sha256 *ctx, uint8_t digest[T3_SHA256_DIGEST])
{
    /* Padding (section 5.1.1): 0x80, zeros, then the length in bits as 64-bit BE. */
    uint32_t bits_hi = ctx->bytes >> 29, bits_lo = ctx->bytes << 3;
    uint8_t i;
    ctx->buf[ctx->fill++] = 0x80;
    if (ctx->fill > T3_SHA256_BLOCK - 8) {
        memset(ctx->buf + ctx->fill, 0, T3_SHA256_BLOCK - ctx->fill);
        compress(ctx->h, ctx->buf);
        ctx->fill = 0;
    }
    memset(ctx->buf + ctx->fill, 0, T3_SHA256_BLOCK - 8 - ctx->fill);
    for (i = 0; i < 4; ++i) {
        ctx->buf[56 + i] = (uint8_t)(bits_hi >> (24 - 8 * i));
        ctx->buf[60 + i] = (uint8_t)(bits_lo >> (24 - 8 * i));
    }
    compress(ctx->h, ctx->buf);
    for (i = 0; i < 32; ++i) digest[i] = (uint8_t)(ctx->h[i / 4] >> (24 - 8 * (i % 4)));
}

static void pad_state(uint32_t state[8], const uint8_t *secret, size_t len, uint8_t pad)
{
    uint8_t block[T3_SHA256_BLOCK];
    size_t i;
    for (i = 0; i < T3_SHA256_BLOCK; ++i) block[i] = (uint8_t)((i < len ? secret[i] : 0) ^ pad);
    memcpy(state, h_initial, 8 * sizeof state[0]);
    compress(state, block);
    memset(block, 0, sizeof block);     /* no key material left on the stack */
}

int t3_hmac_init(t3_hmac_key *key, const uint8_t *secret, size_t len)
{
    if (len < 1 || len > T3_SHA256_BLOCK) return -1;
    pad_state(key->inner, secret, len, 0x36);
    pad_state(key->outer, secret, len, 0x5c);
    return 0;
}

void t3_hmac_begin(const t3_hmac_key *key, t3_sha256 *ctx)
{
    memcpy(ctx->h, key->inner, sizeof ctx->h);
    ctx->bytes = T3_SHA256_BLOCK;
    ctx->fill = 0;
}

void t3_hmac_end(const t3_hmac_key *key, t3_sha256 *ctx, uint8_t mac[T3_SHA256_DIGEST])
{
    uint8_t inner[T3_SHA256_DIGEST];
    t3_sha256_final(ctx, inner);
    memcpy(ctx->h, key->outer, sizeof ctx->h);
    ctx->bytes = T3_SHA256_BLOCK;
    ctx->fill = 0;
    t3_sha256_update(ctx, inner, sizeof inner);
    t3_sha256_final(ctx, mac);
}

void t3_hmac(const t3_hmac_key *key, const uint8_t *msg, size_t len,
             uint8_t mac[T3_SHA256_DIGEST])
{
    t3_sha256 ctx;
    t3_hmac_begin(key, &ctx);
    t3_sha256_update(&ctx, msg, len);
    t3_hmac_end(key, &ctx, mac);
}

int t3_equal(const uint8_t *a, const uint8_t *b, size_t n)
{
    uint8_t diff = 0;
    size_t i;
    for (i = 0; i < n; ++i) diff |= (uint8_t)(a[i] ^ b[i]);
    return diff == 0;
}
