/*
 * t3_avr_bench: the cycles of t3link's primitives on the ATmega328P, in simavr.
 *
 *   simavr -m atmega328p -f 16000000 t3_avr_bench.elf
 *
 * prints one "NAME CYCLES" line each: the timer checked against _delay_ms(10) (160,000
 * and the few cycles of reading the timer), one SHA-256 compression, the HMAC-SHA256 of
 * a SYNC's 25-byte MAC input and of a NORMAL's 21 (with the expanded key: two
 * compressions each), one ChaCha20 block, t3_epoch_derive and t3_link_init (the key's two
 * pad states and the two ChaCha20 keys: six compressions, plus the epoch).  The link's
 * frame-level figures (genuine, forged, stale commands, the worst tick) are in
 * tools/firmware.py cycles.
 */
#include <stdint.h>
#include <util/delay.h>

#include "t3_avr_cycles.h"
#include "t3link.h"

static t3_link link;
static t3_hmac_key key;
static uint8_t secret[32], message[64], digest[32], block[64], nonce[12], entropy[8];

static uint32_t epoch_fn(void *ctx, uint16_t sub)
{
    (void)ctx;
    return t3_epoch_derive(&link.key, 0, 1, sub, entropy);
}

int main(void)
{
    uint32_t t;
    t3_sha256 ctx;
    cycles_start();
    t = cycles_now();
    _delay_ms(10);
    put_value("delay_10ms", cycles_now() - t);
    t3_hmac_init(&key, secret, sizeof secret);
    t3_sha256_init(&ctx);
    t = cycles_now();
    t3_sha256_update(&ctx, message, 64);
    put_value("sha256_block", cycles_now() - t);
    t = cycles_now();
    t3_hmac(&key, message, 25, digest);
    put_value("hmac_sync", cycles_now() - t);
    t = cycles_now();
    t3_hmac(&key, message, 21, digest);
    put_value("hmac_normal", cycles_now() - t);
    t = cycles_now();
    t3_chacha20_block(secret, 1, nonce, block);
    put_value("chacha20_block", cycles_now() - t);
    t = cycles_now();
    (void)t3_epoch_derive(&key, 0, 1, 0, entropy);
    put_value("epoch_derive", cycles_now() - t);
    t = cycles_now();
    (void)t3_link_init(&link, secret, sizeof secret, 1, 0, epoch_fn, 0, 200);
    put_value("link_init", cycles_now() - t);
    done();
    return 0;
}
