/*
 * t3_avr_vectors: SHA-256 and HMAC-SHA256 digests computed on the ATmega328P, in simavr.
 *
 *   simavr -m atmega328p -f 16000000 t3_avr_vectors.elf
 *
 * prints "sha LEN HEX" for messages of 0..VECTOR_MAX bytes (byte i of a message of len
 * bytes is (7 i + len) mod 256: every padding case of one, two and three blocks) and
 * "hmac LEN HEX" for the same messages under a 32-byte key (byte i = i), then "vectors N"
 * (the lines printed).  test/test_firmware.py compares every digest with
 * Python's hashlib and hmac, for the assembly compression (the AVR default) and the C
 * one (-DT3_SHA256_PORTABLE).
 */
#include <stdint.h>

#include "t3_avr_cycles.h"
#include "t3_sha256.h"

#define VECTOR_MAX 130

static uint8_t message[VECTOR_MAX];

static void put_hex_line(const char *kind, uint8_t len, const uint8_t digest[32])
{
    static const char hex[] = "0123456789abcdef";
    uint8_t i;
    while (*kind) put_char(*kind++);
    put_char(' ');
    if (len >= 100) put_char((char)('0' + len / 100));
    if (len >= 10) put_char((char)('0' + len / 10 % 10));
    put_char((char)('0' + len % 10));
    put_char(' ');
    for (i = 0; i < 32; ++i) {
        put_char(hex[digest[i] >> 4]);
        put_char(hex[digest[i] & 15]);
    }
    put_char('\n');
}

int main(void)
{
    t3_hmac_key key;
    t3_sha256 ctx;
    uint8_t secret[32], digest[32];
    uint8_t len, i;
    cycles_start();
    for (i = 0; i < sizeof secret; ++i) secret[i] = i;
    t3_hmac_init(&key, secret, sizeof secret);
    for (len = 0; len <= VECTOR_MAX; ++len) {
        for (i = 0; i < len; ++i) message[i] = (uint8_t)(7 * i + len);
        t3_sha256_init(&ctx);
        t3_sha256_update(&ctx, message, len);
        t3_sha256_final(&ctx, digest);
        put_hex_line("sha", len, digest);
        t3_hmac(&key, message, len, digest);
        put_hex_line("hmac", len, digest);
    }
    put_value("vectors", 2 * (VECTOR_MAX + 1));
    done();
    return 0;
}
