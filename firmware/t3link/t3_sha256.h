/*
 * SHA-256 (FIPS 180-4) and HMAC-SHA256 (RFC 2104) for small microcontrollers.
 *
 * Written for t3link from the two standards; no dynamic allocation, no tables in RAM on
 * AVR (the 64 round constants live in flash, PROGMEM).  The message schedule is the
 * 16-word rolling form, so one compression needs 64 bytes of schedule on the stack
 * instead of 256.
 *
 * HMAC keys are expanded once (t3_hmac_init) into the two SHA-256 states after the key's
 * inner and outer pad blocks; a MAC over a short message then costs two compressions,
 * and the key itself need not be kept in RAM.
 */
#ifndef T3_SHA256_H
#define T3_SHA256_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define T3_SHA256_BLOCK 64
#define T3_SHA256_DIGEST 32

typedef struct {
    uint32_t h[8];          /* chaining state */
    uint32_t bytes;         /* message length so far (< 512 MiB: ample for a link) */
    uint8_t buf[T3_SHA256_BLOCK];
    uint8_t fill;           /* bytes held in buf */
} t3_sha256;

/* A key expanded for HMAC-SHA256: the states after (key ^ ipad) and (key ^ opad). */
typedef struct {
    uint32_t inner[8];
    uint32_t outer[8];
} t3_hmac_key;

void t3_sha256_init(t3_sha256 *ctx);
void t3_sha256_update(t3_sha256 *ctx, const uint8_t *data, size_t len);
void t3_sha256_final(t3_sha256 *ctx, uint8_t digest[T3_SHA256_DIGEST]);

/*
 * Expand a key of 1..64 bytes (a longer key would first be hashed, as RFC 2104 says;
 * the link uses 16..64 bytes, so that case is refused: returns -1).  Returns 0.
 */
int t3_hmac_init(t3_hmac_key *key, const uint8_t *secret, size_t len);
/* Start an HMAC: ctx continues from the inner state. */
void t3_hmac_begin(const t3_hmac_key *key, t3_sha256 *ctx);
/* Finish an HMAC started with t3_hmac_begin and fed with t3_sha256_update. */
void t3_hmac_end(const t3_hmac_key *key, t3_sha256 *ctx, uint8_t mac[T3_SHA256_DIGEST]);
/* One-shot HMAC of a message. */
void t3_hmac(const t3_hmac_key *key, const uint8_t *msg, size_t len,
             uint8_t mac[T3_SHA256_DIGEST]);

/* Zero n bytes at p in a way the optimiser keeps (volatile stores, as Monocypher's
 * crypto_wipe): for keys and key-derived buffers that are not read again. */
void t3_wipe(void *p, size_t n);

/* Constant-time comparison of n bytes: 1 if equal. */
int t3_equal(const uint8_t *a, const uint8_t *b, size_t n);

#ifdef __cplusplus
}
#endif

#endif
