/* SHA-256 and HMAC-SHA256, see t3_sha256.h. */
#include "t3_sha256.h"
#include "t3_bits.h"

#include <string.h>

/* The AVR build runs the assembly compression; -DT3_SHA256_PORTABLE selects the C one there
 * too (the test that compares the two on the chip builds both). */
#if defined(__AVR__) && !defined(T3_SHA256_PORTABLE)
#define T3_SHA256_ASM 1
#else
#define T3_SHA256_ASM 0
#endif

#ifdef __AVR__
#include <avr/pgmspace.h>
#define T3_K_STORAGE PROGMEM
#define T3_K(i) pgm_read_dword(&k_rounds[i])
#else
#define T3_K_STORAGE
#define T3_K(i) (k_rounds[i])
#endif

/* Section 5.3.3: the initial hash value (in flash on AVR too: it is copied, never
 * written). */
static const uint32_t h_initial[8] T3_K_STORAGE = {0x6a09e667UL, 0xbb67ae85UL, 0x3c6ef372UL,
                                                   0xa54ff53aUL, 0x510e527fUL, 0x9b05688cUL,
                                                   0x1f83d9abUL, 0x5be0cd19UL};

static void load_initial(uint32_t h[8])
{
#ifdef __AVR__
    memcpy_P(h, h_initial, sizeof h_initial);
#else
    memcpy(h, h_initial, sizeof h_initial);
#endif
}

#if T3_SHA256_ASM
/* t3_sha256_avr.S: the same compression in AVR assembly (1.6 times faster). */
void t3_sha256_compress_avr(uint32_t h[8], const uint8_t block[T3_SHA256_BLOCK]);
#define compress t3_sha256_compress_avr
#else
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

/* Every rotate of FIPS 180-4 is a byte rotation plus at most three one-bit steps
 * (t3_bits.h), and the three rotates of each Sigma are nested so that the bit steps are
 * shared:
 *   Sigma0(a) = rotr2(a ^ rotr11(a ^ rotr9(a)))  = rotr2 ^ rotr13 ^ rotr22
 *   Sigma1(e) = rotr6(e ^ rotr5(e ^ rotr14(e)))  = rotr6 ^ rotr11 ^ rotr25 */
#define rotr8 t3_rotr8
#define rot16 t3_rot16
#define rotr1 t3_rotr1
#define rotl1 t3_rotl1
#define shr1 t3_shr1

T3_INLINE uint32_t big_sigma0(uint32_t a)
{
    uint32_t t = a ^ rotr1(rotr8(a));                          /* a ^ rotr9 */
    t = a ^ rotr1(rotr1(rotr1(rotr8(t))));                     /* a ^ rotr11(..) */
    return rotr1(rotr1(t));                                    /* rotr2(..) */
}

T3_INLINE uint32_t big_sigma1(uint32_t e)
{
    uint32_t t = e ^ rotl1(rotl1(rot16(e)));                   /* e ^ rotr14 */
    t = e ^ rotl1(rotl1(rotl1(rotr8(t))));                     /* e ^ rotr5(..) */
    return rotl1(rotl1(rotr8(t)));                             /* rotr6(..) */
}

T3_INLINE uint32_t small_sigma0(uint32_t x)
{
    /* rotr7 ^ rotr18 ^ shr3 */
    return rotl1(rotr8(x)) ^ rotr1(rotr1(rot16(x))) ^ shr1(shr1(shr1(x)));
}

T3_INLINE uint32_t small_sigma1(uint32_t x)
{
    /* rotr17 ^ rotr19 ^ shr10: rotr19 = rotr2(rotr17); shr10 = shr2(shr8). */
    uint32_t r17 = rotr1(rot16(x));
    return r17 ^ rotr1(rotr1(r17)) ^ shr1(shr1(x >> 8));
}

/* The working variables and the schedule live in static storage: on AVR every access is
 * then a 2-cycle load or store at a fixed address (a 96-byte stack frame would be reached
 * through pointer arithmetic, as the displacement stops at 63).  compress is therefore not
 * reentrant; nothing in t3link calls it from an interrupt. */
static uint32_t work[8];
static uint32_t sched[16];

/* One round: variables named as for round k of an 8-round group (a = work[A], ...); wk is
 * its schedule word.  Only d and h are written: they are the next group's e and a. */
#define T3_ROUND(A, B, C, D, E, F, G, H, wk, kk)                                           \
    do {                                                                                   \
        uint32_t e_ = work[E], g_ = work[G], t1_, t2_, a_, b_;                             \
        t1_ = work[H] + (kk) + (wk);                                                       \
        t1_ += g_ ^ (e_ & (work[F] ^ g_));                                                 \
        t1_ += big_sigma1(e_);                                                             \
        work[D] += t1_;                                                                    \
        a_ = work[A];                                                                      \
        b_ = work[B];                                                                      \
        t2_ = (a_ & b_) | (work[C] & (a_ | b_));                                           \
        t2_ += big_sigma0(a_);                                                             \
        work[H] = t1_ + t2_;                                                               \
    } while (0)

static void compress(uint32_t h[8], const uint8_t block[T3_SHA256_BLOCK])
{
    /* The schedule is computed in place in 16 words (W[t] overwrites W[t-16]).  The eight
     * working variables do not move: round t uses them renamed by t mod 8, so the rounds
     * are unrolled in groups of eight and each names its variables by constant index.
     * Within a group starting at t (a multiple of 8) the schedule's half t mod 16 is `now`
     * and the other half `other`, so W[t+k-2], W[t+k-7], W[t+k-15] all sit at constant
     * offsets from one of the two. */
    uint8_t i;
    for (i = 0; i < 16; ++i) {
        const uint8_t *b = block + 4 * i;
        sched[i] = ((uint32_t)b[0] << 24) | ((uint32_t)b[1] << 16) | ((uint32_t)b[2] << 8) |
                   b[3];
    }
    memcpy(work, h, sizeof work);
    for (i = 0; i < 64; i += 8) {
        uint32_t *now = sched + (i & 8), *other = sched + ((i & 8) ^ 8);
        if (i >= 16) {
            /* W[t] = s1(W[t-2]) + W[t-7] + s0(W[t-15]) + W[t-16] */
            now[0] += small_sigma1(other[6]) + other[1] + small_sigma0(now[1]);
            now[1] += small_sigma1(other[7]) + other[2] + small_sigma0(now[2]);
            now[2] += small_sigma1(now[0]) + other[3] + small_sigma0(now[3]);
            now[3] += small_sigma1(now[1]) + other[4] + small_sigma0(now[4]);
            now[4] += small_sigma1(now[2]) + other[5] + small_sigma0(now[5]);
            now[5] += small_sigma1(now[3]) + other[6] + small_sigma0(now[6]);
            now[6] += small_sigma1(now[4]) + other[7] + small_sigma0(now[7]);
            now[7] += small_sigma1(now[5]) + now[0] + small_sigma0(other[0]);
        }
        T3_ROUND(0, 1, 2, 3, 4, 5, 6, 7, now[0], T3_K(i));
        T3_ROUND(7, 0, 1, 2, 3, 4, 5, 6, now[1], T3_K(i + 1));
        T3_ROUND(6, 7, 0, 1, 2, 3, 4, 5, now[2], T3_K(i + 2));
        T3_ROUND(5, 6, 7, 0, 1, 2, 3, 4, now[3], T3_K(i + 3));
        T3_ROUND(4, 5, 6, 7, 0, 1, 2, 3, now[4], T3_K(i + 4));
        T3_ROUND(3, 4, 5, 6, 7, 0, 1, 2, now[5], T3_K(i + 5));
        T3_ROUND(2, 3, 4, 5, 6, 7, 0, 1, now[6], T3_K(i + 6));
        T3_ROUND(1, 2, 3, 4, 5, 6, 7, 0, now[7], T3_K(i + 7));
    }
    for (i = 0; i < 8; ++i) h[i] += work[i];
}
#endif

void t3_wipe(void *p, size_t n)
{
    /* Through a volatile pointer: the stores are side effects the optimiser must keep,
     * even into a buffer that is dead afterwards (a plain memset there is removed). */
    volatile uint8_t *q = (volatile uint8_t *)p;
    while (n--) *q++ = 0;
}

void t3_sha256_init(t3_sha256 *ctx)
{
    load_initial(ctx->h);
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

/* Big-endian bytes with constant shifts (byte moves on AVR; a shift by a variable count
 * is a loop of bit steps there). */
static void put_be32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v >> 24);
    p[1] = (uint8_t)(v >> 16);
    p[2] = (uint8_t)(v >> 8);
    p[3] = (uint8_t)v;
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
    put_be32(ctx->buf + 56, bits_hi);
    put_be32(ctx->buf + 60, bits_lo);
    compress(ctx->h, ctx->buf);
    for (i = 0; i < 8; ++i) put_be32(digest + 4 * i, ctx->h[i]);
}

static void pad_state(uint32_t state[8], const uint8_t *secret, size_t len, uint8_t pad)
{
    uint8_t block[T3_SHA256_BLOCK];
    size_t i;
    for (i = 0; i < T3_SHA256_BLOCK; ++i) block[i] = (uint8_t)((i < len ? secret[i] : 0) ^ pad);
    load_initial(state);
    compress(state, block);
    t3_wipe(block, sizeof block);       /* no key material left on the stack */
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
