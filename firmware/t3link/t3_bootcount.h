/*
 * The robot's boot counter in EEPROM: two slots, so that a reset at any byte of a write
 * never gives a count that was used before (part of t3link; protocol v3 section 6).
 *
 * A slot is 7 bytes: 'B', the count (u32 LE), CRC-16/CCITT-FALSE of those five bytes
 * (u16 LE).  The current count is the larger of the valid slots (0 when neither is); a
 * boot writes count + 1 into the other slot, reads it back, and only then uses it.  The
 * slot that holds the current count is never written, so a reset during the write leaves
 * it intact: the next boot reads at least that count and goes above it, whatever the
 * interrupted slot holds (even a torn slot whose CRC happens to match can only hold a
 * count that was never used, or one below the intact slot's).  A count of 0xFFFFFFFF
 * cannot be followed: the counter refuses (a link with no epoch does not start).
 *
 * Stuck-rule and tick-limit epochs need no write at all (t3_epoch_fn's sub argument), so
 * the EEPROM sees one write of 7 bytes per boot.
 */
#ifndef T3_BOOTCOUNT_H
#define T3_BOOTCOUNT_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define T3_BOOTCOUNT_SLOT 7
#define T3_BOOTCOUNT_BYTES (2 * T3_BOOTCOUNT_SLOT)

/* How the counter reaches the EEPROM: byte reads and writes at base + 0 .. base + 13
 * (on AVR: eeprom_read_byte and eeprom_update_byte, which skips unchanged bytes). */
typedef struct {
    uint8_t (*read)(void *ctx, uint16_t addr);
    void (*write)(void *ctx, uint16_t addr, uint8_t value);
    void *ctx;
    uint16_t base;
} t3_eeprom;

/* The count stored now (0: none valid), without writing. */
uint32_t t3_bootcount_read(const t3_eeprom *ee);
/* A boot: store the current count + 1 and set *count to it; returns 0, or -1 when the
 * count cannot go on (0xFFFFFFFF) or the slot does not read back (a failed EEPROM). */
int t3_bootcount_next(const t3_eeprom *ee, uint32_t *count);

#ifdef __cplusplus
}
#endif

#endif
