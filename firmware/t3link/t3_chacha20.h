/*
 * The ChaCha20 block function (RFC 8439 section 2.3) for small microcontrollers.
 *
 * Written for t3link from the RFC: 20 rounds over the state "expand 32-byte k", the key as
 * eight little-endian words, a 32-bit block counter and a 96-bit nonce as three
 * little-endian words.  The link XORs its command and telemetry values with bytes of one
 * block (docs/protocol.md, protocol v3 section 4) and caches the block, so one block
 * serves 16 commands or 8 telemetry frames.
 */
#ifndef T3_CHACHA20_H
#define T3_CHACHA20_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define T3_CHACHA20_KEY 32
#define T3_CHACHA20_NONCE 12
#define T3_CHACHA20_BLOCK 64

/* The 64-byte keystream block `counter` for key and nonce (RFC 8439 2.3.2's test vector:
 * test/test_firmware.py).  Not reentrant (its working state is static, as SHA-256's). */
void t3_chacha20_block(const uint8_t key[T3_CHACHA20_KEY], uint32_t counter,
                       const uint8_t nonce[T3_CHACHA20_NONCE],
                       uint8_t out[T3_CHACHA20_BLOCK]);

#ifdef __cplusplus
}
#endif

#endif
