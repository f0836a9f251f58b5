/* ChaCha20's block function, see t3_chacha20.h. */
#include "t3_chacha20.h"
#include "t3_bits.h"

/* rotl12 = rotr4 of rotl16 (four one-bit steps), rotl7 = rotr1 of rotl8 (one): see
 * t3_bits.h for why. */
#define rotl8 t3_rotl8
#define rotl16 t3_rot16
#define rotr1 t3_rotr1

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
