/* t3_robot: the robot's bounded main loop (t3_robot.h). */
#include "t3_robot.h"

#include <string.h>

static uint32_t robot_epoch(void *ctx, uint16_t sub)
{
    t3_robot *robot = (t3_robot *)ctx;
    /* sub wrapped after 65535 epochs of this boot count: take the next boot count. */
    if (sub == 0 && robot->link.epoch != 0 &&
        t3_bootcount_next(&robot->eeprom, &robot->boot_count) != 0)
        robot->boot_count = 0;    /* cannot go on: an epoch of count 0 is never derived */
    return t3_epoch_derive(&robot->link.key, robot->link.robot_id, robot->boot_count, sub,
                           robot->entropy);
}

int t3_robot_start(t3_robot *robot, const uint8_t *key, size_t key_len, uint16_t robot_id,
                   const t3_eeprom *eeprom, const uint8_t entropy[T3_ENTROPY],
                   uint16_t timeout_ms)
{
    robot->eeprom = *eeprom;
    memcpy(robot->entropy, entropy, T3_ENTROPY);
    if (t3_bootcount_next(&robot->eeprom, &robot->boot_count) != 0) {
        /* No epoch can be had: a link that accepts nothing (t3_link_init fails closed). */
        t3_link_init(&robot->link, key, key_len, 1, robot_id, NULL, NULL, timeout_ms);
        return -1;
    }
    return t3_link_init(&robot->link, key, key_len, 1, robot_id, robot_epoch, robot,
                        timeout_ms);
}

void t3_robot_init(t3_robot *robot, const t3_transport *transport, t3_tick_fn tick_fn,
                   void *tick_ctx, double v_max, double omega_max, double a_max,
                   double alpha_max, uint8_t hard_stop, uint16_t tick_ms)
{
    robot->transport = *transport;
    robot->tick_fn = tick_fn;
    robot->tick_ctx = tick_ctx;
    robot->v_max = v_max;
    robot->omega_max = omega_max;
    robot->hard_stop = hard_stop;
    robot->tick_ms = tick_ms;
    robot->next_tick_ms = transport->now_ms(transport->ctx) + tick_ms;
    robot->ticks = robot->late_ticks = robot->units = robot->capped = robot->guarded = 0;
    t3_drive_init(&robot->drive, a_max, alpha_max, tick_ms * 0.001);
}

static double clamp(double value, double limit)
{
    return value > limit ? limit : (value < -limit ? -limit : value);
}

void t3_robot_tick(t3_robot *robot, uint32_t now_ms)
{
    int16_t v_code, omega_code;
    double v, omega;
    t3_pose pose;
    uint8_t frame[T3_WIRE_MAX];
    size_t n;
    uint8_t driving = t3_link_drive(&robot->link, now_ms, &v_code, &omega_code);
    v = clamp(v_code * 0.001, robot->v_max);
    omega = clamp(omega_code * 0.001, robot->omega_max);
    if (!driving && (robot->hard_stop || robot->link.failsafe)) t3_drive_hard_stop(&robot->drive);
    t3_drive_limit(&robot->drive, &v, &omega);
    robot->tick_fn(robot->tick_ctx, driving, v, omega, &pose);
    n = t3_link_next_frame(&robot->link, &pose, frame);
    robot->transport.send(robot->transport.ctx, frame, (uint8_t)n);
    robot->ticks++;
}

uint8_t t3_robot_poll(t3_robot *robot)
{
    uint8_t unit[T3_ROBOT_UNIT], n, i, k, ticked = 0;
    t3_command cmd;
    const t3_transport *io = &robot->transport;
    uint32_t now_ms = io->now_ms(io->ctx);
    /* The tick first: it runs as soon as the loop comes round, whatever is waiting. */
    if ((int32_t)(now_ms - robot->next_tick_ms) >= 0) {
        t3_robot_tick(robot, now_ms);
        ticked = 1;
        robot->next_tick_ms += robot->tick_ms;
        /* A whole tick behind (a stall): start the schedule again rather than run a burst. */
        if ((int32_t)(now_ms - robot->next_tick_ms) >= 0) {
            robot->late_ticks++;
            robot->next_tick_ms = now_ms + robot->tick_ms;
        }
    }
    for (k = 0; k < T3_ROBOT_RX_CAP; ++k) {
        if (k > 0 || ticked) now_ms = io->now_ms(io->ctx);
        if ((int32_t)(robot->next_tick_ms - now_ms) <= T3_ROBOT_GUARD_MS) {
            robot->guarded++;
            return ticked;
        }
        n = io->receive(io->ctx, unit);
        if (n == 0) break;
        if (n > T3_ROBOT_UNIT) n = T3_ROBOT_UNIT;
        robot->units++;
        /* One payload is one frame without its delimiters (docs/protocol.md section 2). */
        if (io->framed) t3_link_feed(&robot->link, 0, now_ms, &cmd);
        for (i = 0; i < n; ++i) t3_link_feed(&robot->link, unit[i], now_ms, &cmd);
        if (io->framed) t3_link_feed(&robot->link, 0, now_ms, &cmd);
    }
    if (k == T3_ROBOT_RX_CAP) robot->capped++;
    return ticked;
}

#if defined(__AVR__)
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>

static volatile uint8_t wdt_fired;
static volatile uint16_t wdt_sample;

ISR(WDT_vect)
{
    wdt_sample = TCNT1;
    wdt_fired = 1;
}

uint8_t t3_robot_entropy(uint8_t out[T3_ENTROPY])
{
    t3_sha256 hash;
    uint8_t digest[T3_SHA256_DIGEST], i, sample[2], from_watchdog = 0;
    TCCR1A = 0;
    TCCR1B = 1 << CS10;
    wdt_reset();
    WDTCSR = (1 << WDCE) | (1 << WDE);
    WDTCSR = 1 << WDIE;                      /* interrupt only, every ~16 ms */
    t3_sha256_init(&hash);
    sei();
    for (i = 0; i < T3_ROBOT_ENTROPY_SAMPLES; ++i) {
        /* At most 10 Timer1 overflows (41 ms) per sample: a watchdog that never interrupts
         * (simavr 1.6 has no interrupt-only mode) must not hang the boot. */
        uint8_t overflows = 0;
        wdt_fired = 0;
        TIFR1 = 1 << TOV1;
        while (!wdt_fired && overflows < 10) {
            if (TIFR1 & (1 << TOV1)) {
                TIFR1 = 1 << TOV1;
                overflows++;
            }
        }
        if (wdt_fired) {
            from_watchdog++;
        } else {
            wdt_sample = TCNT1;
        }
        sample[0] = (uint8_t)wdt_sample;
        sample[1] = (uint8_t)(wdt_sample >> 8);
        t3_sha256_update(&hash, sample, sizeof sample);
    }
    cli();
    wdt_disable();
    TCCR1B = 0;
    t3_sha256_final(&hash, digest);
    memcpy(out, digest, T3_ENTROPY);
    t3_wipe(digest, sizeof digest);
    return from_watchdog;
}

static uint8_t ee_read(void *ctx, uint16_t addr)
{
    (void)ctx;
    return eeprom_read_byte((const uint8_t *)(uintptr_t)addr);
}

static void ee_write(void *ctx, uint16_t addr, uint8_t value)
{
    (void)ctx;
    eeprom_update_byte((uint8_t *)(uintptr_t)addr, value);
}

void t3_robot_avr_eeprom(t3_eeprom *eeprom, uint16_t base)
{
    eeprom->read = ee_read;
    eeprom->write = ee_write;
    eeprom->ctx = NULL;
    eeprom->base = base;
}
#endif
