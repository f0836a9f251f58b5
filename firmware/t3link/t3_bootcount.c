/* The two-slot EEPROM boot counter, see t3_bootcount.h. */
#include "t3_bootcount.h"

#include "t3link.h"

#define MAGIC 'B'

/* Slot `which` (0, 1): 1 and its count if valid. */
static int slot(const t3_eeprom *ee, uint8_t which, uint32_t *count)
{
    uint8_t raw[T3_BOOTCOUNT_SLOT], i;
    uint16_t at = (uint16_t)(ee->base + which * T3_BOOTCOUNT_SLOT);
    for (i = 0; i < T3_BOOTCOUNT_SLOT; ++i) raw[i] = ee->read(ee->ctx, (uint16_t)(at + i));
    if (raw[0] != MAGIC ||
        t3_crc16(raw, 5) != (uint16_t)(raw[5] | ((uint16_t)raw[6] << 8)))
        return 0;
    *count = (uint32_t)raw[1] | ((uint32_t)raw[2] << 8) | ((uint32_t)raw[3] << 16) |
             ((uint32_t)raw[4] << 24);
    return 1;
}

/* The current count and the slot that holds it (the other is the one to write). */
static uint32_t current(const t3_eeprom *ee, uint8_t *holder)
{
    uint32_t a = 0, b = 0;
    int va = slot(ee, 0, &a), vb = slot(ee, 1, &b);
    if (vb && (!va || b > a)) {
        *holder = 1;
        return b;
    }
    *holder = 0;
    return va ? a : 0;
}

uint32_t t3_bootcount_read(const t3_eeprom *ee)
{
    uint8_t holder;
    return current(ee, &holder);
}

int t3_bootcount_next(const t3_eeprom *ee, uint32_t *count)
{
    uint8_t holder, raw[T3_BOOTCOUNT_SLOT], i;
    uint32_t next = current(ee, &holder), check = 0;
    uint16_t crc, at;
    if (next == 0xFFFFFFFFUL) return -1;
    ++next;
    raw[0] = MAGIC;
    for (i = 0; i < 4; ++i) raw[1 + i] = (uint8_t)(next >> (8 * i));
    crc = t3_crc16(raw, 5);
    raw[5] = (uint8_t)crc;
    raw[6] = (uint8_t)(crc >> 8);
    /* Into the slot that does not hold the current count. */
    at = (uint16_t)(ee->base + (holder ^ 1) * T3_BOOTCOUNT_SLOT);
    for (i = 0; i < T3_BOOTCOUNT_SLOT; ++i) ee->write(ee->ctx, (uint16_t)(at + i), raw[i]);
    if (!slot(ee, holder ^ 1, &check) || check != next) return -1;
    *count = next;
    return 0;
}
