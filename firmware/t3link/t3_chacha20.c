/* ChaCha20's block function, see t3_chacha20.h. */
#include "t3_chacha20.h"

#if defined(__GNUC__)
#define T3_INLINE static inline __attribute__((always_inline))
#else
#define T3_INLINE static inline
#endif
#if defined(__AVR__) && defined(__GNUC__)
/* Keeps avr-gcc from folding one-bit rotations back into a loop of bit steps. */
#define T3_OPAQUE(x) __asm__("" : "+r"(x))
#else
#define T3_OPAQUE(x) ((void)0)
#endif

/* On an 8-bit core a rotate by 8 or 16 is byte moves and one by a single bit five
 * instructions, while a rotate by n bits is a loop of n steps: so rotl12 = rotr4 of rotl16
 * (four steps) and rotl7 = rotr1 of rotl8 (one step). */
T3_INLINE uint32_t rotl8(uint32_t x) { return (x << 8) | (x >> 24); }
T3_INLINE uint32_t rotl16(uint32_t x) { return (x << 16) | (x >> 16); }
T3_INLINE uint32_t rotr1(uint32_t x) { T3_OPAQUE(x); return (x >> 1) | (x << 31); }
T3_INLINE uint32_t rotl12(uint32_t x)
{
    return rotr1(rotr1(rotr1(rotr1(rotl16(x)))));
}
T3_INLINE uint32_t rotl7(uint32_t x) { return rotr1(rotl8(x)); }

/* The working state in static storage: fixed addresses are 2-cycle loads and stores on
 * AVR (see t3_sha256.c). */
static uint32_t x_state[16];

#define T3_QR(a, b, c, d)                                                      \
    do {                                                                       \
        uint32_t a_ = x_state[a], b_ = x_state[b], c_ = x_state[c], d_ = x_state[d]; \
        a_ += b_; d_ = rotl16(d_ ^ a_);                                        \
        c_ += d_; b_ = rotl12(b_ ^ c_);                                        \
        a_ += b_; d_ = rotl8(d_ ^ a_);                                         \
        c_ += d_; b_ = rotl7(b_ ^ c_);                                         \
        x_state[a] = a_; x_state[b] = b_; x_state[c] = c_; x_state[d] = d_;   \
    } while (0)

static uint32_t le32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}

static void initial(uint32_t s[16], const uint8_t key[T3_CHACHA20_KEY], uint32_t counter,
                    const uint8_t nonce[T3_CHACHA20_NONCE])
{
    uint8_t i;
    s[0] = 0x61707865UL;        /* "expand 32-byte k" */
    s[1] = 0x3320646eUL;
    s[2] = 0x79622d32UL;
    s[3] = 0x6b206574UL;
    for (i = 0; i < 8; ++i) s[4 + i] = le32(key + 4 * i);
    s[12] = counter;
    for (i = 0; i < 3; ++i) s[13 + i] = le32(nonce + 4 * i);
}

void t3_chacha20_block(const uint8_t key[T3_CHACHA20_KEY], uint32_t counter,
                       const uint8_t nonce[T3_CHACHA20_NONCE], uint8_t out[T3_CHACHA20_BLOCK])
{
    uint32_t s[16];
    uint8_t i;
    initial(s, key, counter, nonce);
    for (i = 0; i < 16; ++i) x_state[i] = s[i];
    for (i = 0; i < 10; ++i) {
        T3_QR(0, 4, 8, 12);
        T3_QR(1, 5, 9, 13);
        T3_QR(2, 6, 10, 14);
        T3_QR(3, 7, 11, 15);
        T3_QR(0, 5, 10, 15);
        T3_QR(1, 6, 11, 12);
        T3_QR(2, 7, 8, 13);
        T3_QR(3, 4, 9, 14);
    }
    for (i = 0; i < 16; ++i) {
        uint32_t v = x_state[i] + s[i];
        out[4 * i] = (uint8_t)v;
        out[4 * i + 1] = (uint8_t)(v >> 8);
        out[4 * i + 2] = (uint8_t)(v >> 16);
        out[4 * i + 3] = (uint8_t)(v >> 24);
    }
}
