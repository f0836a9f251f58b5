/* t3_robot: the robot's main loop around t3_link, bounded and fail-safe (issue 19).
 *
 * The same loop runs in the Arduino sketch (firmware/arduino/t3robot, an NRF24L01 on RF24),
 * in the bare-metal ATmega328P firmware the simulated chip runs (firmware/avr/robot_main.c,
 * a UART) and in the cycle bench (firmware/avr/cycles.c, a simulated radio): the radio sits
 * behind a small transport, the motors and the pose behind one call per tick.
 *
 * Each t3_robot_poll runs the tick if it is due, then reads at most T3_ROBOT_RX_CAP units
 * from the transport (radio payloads, or UART chunks of at most one frame), and none within
 * T3_ROBOT_GUARD_MS of the next tick, so no flood can delay the 20 ms tick: what is not read
 * waits in the radio's FIFO, which drops the overflow, and the link's own MAC budget bounds
 * what the rest costs.  (A command that lands in the guard is applied one tick later.)  A tick applies t3_link_drive (watchdog,
 * STOP, fail-safe) through the robot's speed limits and the drive's acceleration limits;
 * while the fail-safe is latched the set-points drop to zero at once (no ramp: the link is
 * being attacked or is broken), so the stop reaches the motors in the tick it latched.
 */
#ifndef T3_ROBOT_H
#define T3_ROBOT_H

#include <stdint.h>

#include "t3_bootcount.h"
#include "t3link.h"

#ifdef __cplusplus
extern "C" {
#endif

#ifndef T3_ROBOT_RX_CAP
#define T3_ROBOT_RX_CAP 4          /* units read per poll: above the NRF24's 3-deep FIFO */
#endif
#define T3_ROBOT_UNIT 32           /* largest unit: an NRF24 payload */
#ifndef T3_ROBOT_GUARD_MS
/* No unit is read this close to the tick: more than this many ms must be left (on the ms
 * clock, so more than GUARD ms of real time).  A unit costs at most one MAC check and a
 * decryption, so it ends at most (that cost - GUARD) after the tick was due, within the
 * tick's 2 ms: on the ATmega328P 68,100 cycles (4.3 ms) with the assembly compression,
 * 89,300 (5.6 ms) with the portable C one (firmware/README.md), on a PC microseconds.
 * The guard is also how early a command must arrive to act at the coming tick (a frame
 * that lands later waits for the tick after, a tick more of delay for the laptop's loop):
 * on the simulated chip a frame had to land 8-9 ms before the tick with a guard of 6 ms,
 * 5-6 ms with 3 (the laptop's view, ticks placed by the telemetry's arrivals; the Python
 * emulator: 1 ms; firmware/README.md). */
#if defined(__AVR__) && defined(T3_SHA256_PORTABLE)
#define T3_ROBOT_GUARD_MS 4
#elif defined(__AVR__)
#define T3_ROBOT_GUARD_MS 3
#else
#define T3_ROBOT_GUARD_MS 1
#endif
#endif

typedef struct {
    /* The next received unit into buf[T3_ROBOT_UNIT]: its length, 0 when there is none. */
    uint8_t (*receive)(void *ctx, uint8_t *buf);
    /* Send one frame of the link, n bytes with its delimiters. */
    void (*send)(void *ctx, const uint8_t *frame, uint8_t n);
    void *ctx;
    /* 1: a unit is one radio payload, a frame without its delimiters; 0: a byte stream
     * (then a unit must end at the first delimiter: at most one frame per unit). */
    uint8_t framed;
    /* The clock in milliseconds (millis()). */
    uint32_t (*now_ms)(void *ctx);
} t3_transport;

/* The robot's hardware for one tick: apply (v m/s, omega rad/s; both 0 when not driving)
 * to the motors, and give the pose of the tick's frame. */
typedef void (*t3_tick_fn)(void *ctx, uint8_t driving, double v, double omega, t3_pose *pose);

typedef struct {
    t3_link link;
    t3_drive drive;
    t3_transport transport;
    t3_tick_fn tick_fn;
    void *tick_ctx;
    double v_max, omega_max;   /* the robot's own limits, on top of the laptop's */
    uint8_t hard_stop;         /* 1: every stop drops the set-points at once */
    uint16_t tick_ms;
    uint32_t next_tick_ms;
    /* statistics */
    uint32_t ticks;            /* ticks run */
    uint32_t late_ticks;       /* ticks started a whole tick or more late (rescheduled) */
    uint32_t units;            /* units read */
    uint32_t capped;           /* polls that stopped at T3_ROBOT_RX_CAP */
    uint32_t guarded;          /* polls that left units unread for the coming tick */
    /* epochs (v3 section 6) */
    t3_eeprom eeprom;
    uint32_t boot_count;
    uint8_t entropy[T3_ENTROPY];
} t3_robot;

/* The boot of the link: the next boot count from the EEPROM (written before use), then
 * t3_link_init with epochs t3_epoch_derive(key, robot_id, boot count, sub, entropy) (a new
 * boot count when sub wraps).  Returns t3_link_init's result; a boot counter that cannot
 * go on (or does not read back) gives -1 too, with the link closed (accepts nothing, never
 * drives).  The caller wipes its key buffer (t3_wipe). */
int t3_robot_start(t3_robot *robot, const uint8_t *key, size_t key_len, uint16_t robot_id,
                   const t3_eeprom *eeprom, const uint8_t entropy[T3_ENTROPY],
                   uint16_t timeout_ms);
/* Set up the loop around an initialised link (the caller owns t3_link_init and its
 * result); the first tick is due tick_ms from now. */
void t3_robot_init(t3_robot *robot, const t3_transport *transport, t3_tick_fn tick_fn,
                   void *tick_ctx, double v_max, double omega_max, double a_max,
                   double alpha_max, uint8_t hard_stop, uint16_t tick_ms);
/* One pass of the main loop: the tick if it is due (at most one), then at most
 * T3_ROBOT_RX_CAP units into the link, while the tick is more than T3_ROBOT_GUARD_MS away.
 * Returns 1 when a tick ran. */
uint8_t t3_robot_poll(t3_robot *robot);
/* The tick alone (t3_robot_poll calls it when due): drive, limits, hardware, frame out. */
void t3_robot_tick(t3_robot *robot, uint32_t now_ms);

#if defined(__AVR__)
#define T3_ROBOT_ENTROPY_SAMPLES 32
/* 8 bytes of entropy from the watchdog timer's jitter: the watchdog runs on its own 128 kHz
 * RC oscillator, the CPU on its crystal; 32 watchdog interrupts (about 0.5 s) each sample
 * Timer1 counting CPU cycles, and SHA-256 of the samples gives the bytes.  Returns how
 * many samples the watchdog's interrupt took (a sample waits at most 41 ms, then takes
 * Timer1 as it is: no jitter; simavr 1.6's watchdog does not run this mode, so there
 * it is 1 of 32, the same bytes every boot, and the epoch's freshness rests on the boot
 * count alone).  Takes Timer1 and the watchdog
 * (both left off: re-enable the watchdog after) and WDT_vect; call with interrupts off. */
uint8_t t3_robot_entropy(uint8_t out[T3_ENTROPY]);
/* The EEPROM of the chip (avr/eeprom.h: read byte, update byte) for t3_bootcount. */
void t3_robot_avr_eeprom(t3_eeprom *eeprom, uint16_t base);
#endif

#ifdef __cplusplus
}
#endif

#endif
