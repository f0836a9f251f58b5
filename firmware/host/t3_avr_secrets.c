/*
 * t3_avr_secrets: after t3_hmac_init, and after t3_link_init, on the ATmega328P, is any of
 * the raw key left in RAM?
 *
 * The key is made on the stack (as a sketch copies it out of flash), the key expanded (or
 * the link started) and the buffer wiped with t3_wipe, as the API asks of its caller; then
 * the whole RAM (0x100 .. RAMEND: data, bss, the free space and the dead stack below this
 * frame) is searched for every 8-byte window of the key, of key ^ ipad and of key ^ opad
 * (the HMAC pad blocks, which hold the key as well).  The patterns are computed byte by
 * byte, so the search keeps no copy of them.  Prints "hmac_hits N" and "link_hits N" (0:
 * none), "init 1" and "wiped 1" (the caller's buffer reads as zeros).  Run in simavr
 * (test/test_firmware.py).
 */
#include <stddef.h>
#include <stdint.h>

#include "t3_avr_cycles.h"
#include "t3link.h"

#define KEY_LEN 32
#define WINDOW 8

static t3_link link;

static uint8_t key_byte(uint8_t i) { return (uint8_t)(0xA5 ^ (uint8_t)(37 * i + 11)); }

static uint32_t epoch_fn(void *ctx, uint16_t sub)
{
    (void)ctx;
    return 0x1234u + sub;
}

static t3_hmac_key expanded;

/* Expand the key alone (link 0) or start the link (1) from a key on the stack; wipe it. */
static uint8_t __attribute__((noinline)) start(uint8_t with_link, uint8_t *wiped)
{
    uint8_t key[KEY_LEN], i, ok = 1;
    for (i = 0; i < KEY_LEN; ++i) key[i] = key_byte(i);
    if (with_link) ok = t3_link_init(&link, key, sizeof key, 1, 7, epoch_fn, NULL, 200) == 0;
    else ok = t3_hmac_init(&expanded, key, sizeof key) == 0;
    t3_wipe(key, sizeof key);
    *wiped = 1;
    for (i = 0; i < KEY_LEN; ++i) *wiped &= (uint8_t)(((volatile uint8_t *)key)[i] == 0);
    return ok;
}

static uint16_t scan(void)
{
    static const uint8_t pads[3] = {0x00, 0x36, 0x5c};
    uint16_t hits = 0;
    const volatile uint8_t *ram = (const volatile uint8_t *)0;
    uint16_t at;
    for (at = 0x100; at + WINDOW <= RAMEND + 1; ++at) {
        uint8_t off, pad;
        for (pad = 0; pad < 3; ++pad) {
            for (off = 0; off + WINDOW <= KEY_LEN; ++off) {
                uint8_t j = 0;
                while (j < WINDOW && ram[at + j] == (uint8_t)(key_byte(off + j) ^ pads[pad]))
                    ++j;
                if (j == WINDOW) ++hits;
            }
        }
    }
    return hits;
}

int main(void)
{
    uint8_t wiped_hmac = 0, wiped_link = 0, ok;
    cycles_start();
    ok = start(0, &wiped_hmac);
    put_value("hmac_hits", scan());
    ok &= start(1, &wiped_link);
    put_value("link_hits", scan());
    put_value("init", ok);
    put_value("wiped", (uint32_t)(wiped_hmac & wiped_link));
    done();
    return 0;
}
