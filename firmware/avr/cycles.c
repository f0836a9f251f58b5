/*
 * cycles: the robot's loop on a 16 MHz ATmega328P, timed in CPU cycles (issue 19).
 *
 * Built by `python3 tools/firmware.py cycles` with avr-gcc and run in simavr (which executes
 * the chip cycle by cycle, so every count here is exact and repeats whatever the host's
 * load).  The loop is the firmware's own (t3_robot.h: the tick when due, then at most
 * T3_ROBOT_RX_CAP payloads per pass) over a simulated NRF24L01: a 3-payload receive FIFO that drops what
 * arrives while it is full, as the chip does.  Into it: the laptop's genuine commands at
 * 50 Hz and, in the flood scenarios, an attacker's payloads at the radio's full rate (one
 * 17-byte payload at 1 Mbps is 209 us on the air, plus 130 us of the transmitter's settling
 * between packets: one per 340 us, FLOOD_CYCLES).
 *
 * The clock is Timer1 at the CPU clock (no prescaler) with its overflows counted: a 32-bit
 * cycle count, checked once against _delay_ms(10) = 160,000 cycles.  The laptop and the
 * attacker run on this chip too, but off the robot's clock: their work (the genuine
 * command's HMAC, the attacker's CRC) takes no time on the robot's clock, which is the
 * clock of the loop's schedule and of every figure (their own cost is subtracted).
 *
 * T3_SCENARIO (compile time): 0 clean traffic for 10 s; 1 forged SYNC (valid CRC, guessed
 * MAC), 2 stale (echo 12 ticks old), 3 malformed (valid CRC, version 1 header) frames at
 * the radio's full rate for 10 s after 1 s of clean traffic; 4 a trickle of forged SYNC
 * frames, far below the MAC budget, against docs/protocol.md section 7.4 (the fail-safe
 * latches at 8 MAC failures within 50 ticks and is released by 25 authentic commands in a
 * row): after 1 s of clean traffic one forgery per 150 ms for 3 s (7 per second: never 8
 * within 50 ticks), one per 100 ms for 1 s (latches), one per 400 ms for 3 s (fewer than 25
 * commands between two failures: held), then none for 3 s (released).  The results go out of UART0
 * as `T3 name value` lines (simavr prints them), then the chip sleeps with interrupts off,
 * which ends simavr.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <stdlib.h>
#include <string.h>
#include <util/delay.h>

#include "t3_robot.h"

#ifndef T3_SCENARIO
#define T3_SCENARIO 0
#endif

#define CYCLES_PER_MS 16000UL
#define TICK_CYCLES (20UL * CYCLES_PER_MS)
#define FLOOD_CYCLES 5440UL                 /* 340 us: the radio's full rate */
#define LEAD_MS (T3_SCENARIO ? 1000UL : 0UL)
#define FLOOD_MS 10000UL
#define END_MS (LEAD_MS + FLOOD_MS)
#define COMMAND_OFFSET_CYCLES (5UL * CYCLES_PER_MS)   /* genuine ones land 5 ms into a tick */
#define FIFO_DEPTH 3
/* Scenario 4's phases (ms of the robot's clock) and the forgeries' periods in each. */
#define TRICKLE_BURST_MS 4000UL
#define TRICKLE_HOLD_MS 5000UL
#define TRICKLE_STOP_MS 8000UL
#define TRICKLE_BELOW_PERIOD (150UL * CYCLES_PER_MS)
#define TRICKLE_BURST_PERIOD (100UL * CYCLES_PER_MS)
#define TRICKLE_HOLD_PERIOD (400UL * CYCLES_PER_MS)

/* ---- the cycle clock ------------------------------------------------------------------ */
static volatile uint16_t overflows;

ISR(TIMER1_OVF_vect) { overflows++; }

static uint32_t paused, pause_start;

static uint32_t raw_cycles(void)
{
    uint8_t sreg = SREG;
    uint16_t high, low;
    cli();
    low = TCNT1;
    high = overflows;
    /* An overflow not yet serviced (interrupts off): count it if TCNT1 wrapped before. */
    if ((TIFR1 & (1 << TOV1)) && low < 0x8000) high++;
    SREG = sreg;
    return ((uint32_t)high << 16) | low;
}

/* The robot's clock: the cycles less those the laptop and the attacker took.  (Stopping
 * Timer1 would do it on a chip, but simavr's Timer1 does not resume its count.) */
static uint32_t cycles(void) { return raw_cycles() - paused; }
static uint32_t robot_ms(void *ctx)
{
    (void)ctx;
    return cycles() / CYCLES_PER_MS;
}

static void clock_stop(void) { pause_start = raw_cycles(); }
static void clock_run(void) { paused += raw_cycles() - pause_start; }

/* ---- output --------------------------------------------------------------------------- */
static void put_char(char c)
{
    while (!(UCSR0A & (1 << UDRE0))) {}
    UDR0 = (uint8_t)c;
}

static void put_text(const char *text)
{
    while (*text) put_char(*text++);
}

/* Names live in flash (PSTR): the chip's 2 KB of RAM are the robot's. */
static void put_text_P(const char *text)
{
    char c;
    while ((c = (char)pgm_read_byte(text++)) != 0) put_char(c);
}

static void put_named(const char *name_P, const char *suffix_P, uint32_t value)
{
    char digits[11];
    put_text_P(PSTR("T3 "));
    put_text_P(name_P);
    if (suffix_P) put_text_P(suffix_P);
    put_char(' ');
    put_text(ultoa(value, digits, 10));
    put_char('\n');
}

#define put_value(name, value) put_named(PSTR(name), NULL, value)

/* ---- the link ------------------------------------------------------------------------ */
static const uint8_t KEY[32] PROGMEM = {
    0x00, 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x08, 0x09, 0x0a, 0x0b, 0x0c, 0x0d, 0x0e, 0x0f,
    0x10, 0x11, 0x12, 0x13, 0x14, 0x15, 0x16, 0x17, 0x18, 0x19, 0x1a, 0x1b, 0x1c, 0x1d, 0x1e, 0x1f};
static const uint8_t WRONG_KEY[32] PROGMEM = {
    0xa5, 0x5a, 0xa5, 0x5a, 0xa5, 0x5a, 0xa5, 0x5a, 0xa5, 0x5a, 0xa5, 0x5a, 0xa5, 0x5a, 0xa5, 0x5a,
    0xa5, 0x5a, 0xa5, 0x5a, 0xa5, 0x5a, 0xa5, 0x5a, 0xa5, 0x5a, 0xa5, 0x5a, 0xa5, 0x5a, 0xa5, 0x5a};

static uint32_t fixed_epoch(void *ctx, uint16_t sub)
{
    (void)ctx;
    return 0x1234567UL + sub;
}

/* ---- the simulated radio -------------------------------------------------------------- */
enum { GENUINE, FORGED, STALE, MALFORMED, KINDS };

typedef struct {
    uint8_t data[T3_WIRE_MAX];
    uint8_t n, kind;
} payload;

static t3_robot robot;
static payload fifo[FIFO_DEPTH];
static uint8_t fifo_head, fifo_count;
static uint32_t next_genuine = COMMAND_OFFSET_CYCLES, next_flood = LEAD_MS * CYCLES_PER_MS;
static uint32_t laptop_counter = 1, attacker_counter = 40000UL, lfsr = 0xACE1u;
static uint8_t forged_raw[20];   /* a SYNC of the wrong key, decoded: its MAC is re-guessed */
static uint8_t forged_len;
static uint32_t radio_lost[KINDS], delivered[KINDS];

static void push(const uint8_t *frame, size_t n, uint8_t kind)
{
    payload *slot;
    if (fifo_count == FIFO_DEPTH) {
        radio_lost[kind]++;               /* the NRF24's RX FIFO is full: the chip drops it */
        return;
    }
    slot = &fifo[(fifo_head + fifo_count++) % FIFO_DEPTH];
    /* A payload is the frame without its two delimiters. */
    memcpy(slot->data, frame + 1, n - 2);
    slot->n = (uint8_t)(n - 2);
    slot->kind = kind;
}

static uint8_t guess(void)
{
    lfsr = lfsr * 1103515245UL + 12345UL;
    return (uint8_t)(lfsr >> 16);
}

static uint32_t newest_tick(void) { return robot.link.tick ? robot.link.tick - 1 : 0; }

static void attacker_frame(void)
{
    uint8_t raw[20], frame[T3_WIRE_MAX];
    uint8_t kind = T3_SCENARIO == 1 || T3_SCENARIO == 4 ? FORGED
                   : T3_SCENARIO == 2 ? STALE : MALFORMED;
    /* The echo the attacker reads off the telemetry (its tick is in clear): the newest for
     * a forgery, 12 ticks old (beyond the freshness window of 10) for a stale frame. */
    uint32_t echo = newest_tick() - (kind == STALE ? 12 : 0);
    uint8_t i;
    memcpy(raw, forged_raw, forged_len);
    attacker_counter++;
    raw[1] = (uint8_t)attacker_counter;
    raw[2] = (uint8_t)(attacker_counter >> 8);
    raw[3] = (uint8_t)(attacker_counter >> 16);
    raw[4] = (uint8_t)(attacker_counter >> 24);
    raw[5] = (uint8_t)((attacker_counter & 0x0F) << 4 | (echo & 0x0F));
    for (i = 0; i < T3_MAC_LEN; ++i) raw[forged_len - T3_MAC_LEN + i] = guess();
    if (kind == MALFORMED) raw[0] = (uint8_t)((raw[0] & 0x3F) | 0x40);   /* version 1 */
    push(frame, t3_frame(raw, forged_len, frame), kind);
}

static void laptop_frame(void)
{
    uint8_t frame[T3_WIRE_MAX];
    /* SYNC first and every 10th (the counter in full), NORMAL between; 0.3 m/s, 0.5 rad/s. */
    uint8_t kind = laptop_counter < 4 || laptop_counter % 10 == 0 ? T3_KIND_SYNC : T3_KIND_NORMAL;
    size_t n = t3_encode_command(kind, laptop_counter++, robot.link.epoch, newest_tick(), 300,
                                 500, 0, &robot.link.key, 0, frame);
    push(frame, n, GENUINE);
}

/* When the attacker's next payload comes after one at `at` (cycles). */
static uint32_t next_attack(uint32_t at)
{
    if (T3_SCENARIO != 4) return at + FLOOD_CYCLES;
    if (at < TRICKLE_BURST_MS * CYCLES_PER_MS) return at + TRICKLE_BELOW_PERIOD;
    if (at < TRICKLE_HOLD_MS * CYCLES_PER_MS) return at + TRICKLE_BURST_PERIOD;
    if (at < TRICKLE_STOP_MS * CYCLES_PER_MS - TRICKLE_HOLD_PERIOD)
        return at + TRICKLE_HOLD_PERIOD;
    return UINT32_MAX;                     /* the trickle has stopped */
}

/* Everything that arrived by `now` (cycles), in time order; runs with the clock stopped. */
static void arrivals(uint32_t now)
{
    clock_stop();
    for (;;) {
        uint8_t flood = T3_SCENARIO != 0 && next_flood <= now && next_flood < next_genuine;
        if (flood) {
            attacker_frame();
            next_flood = next_attack(next_flood);
        } else if (next_genuine <= now) {
            laptop_frame();
            next_genuine += TICK_CYCLES;
        } else {
            break;
        }
    }
    clock_run();
}

/* ---- what is measured ------------------------------------------------------------------ */
typedef struct {
    uint32_t n, max, total;
} stat;

static stat unit_cost[KINDS], tick_cost, drive_cost, telemetry_cost, seal_cost, late;
static uint32_t unit_start, tick_fn_start, poll_start;
static int8_t open_kind = -1;      /* the unit being fed since unit_start, if any */
static uint8_t ticked, seal_tick;
static uint32_t link_cycles, failsafe_tick, zero_tick, moving_ticks, late_2ms;
static uint8_t failsafe_seen, zero_seen;
/* After the first latch: ticks latched, those of them with the motors not at zero, the
 * tick of the release and the ticks driven after it. */
static uint32_t latched_ticks, latched_moving, release_tick, released_moving;
static uint8_t release_seen;

static void add(stat *s, uint32_t value)
{
    s->n++;
    s->total += value;
    if (value > s->max) s->max = value;
}

/* The unit fed since unit_start ends now. */
static void close_unit(uint32_t now)
{
    if (open_kind >= 0) {
        add(&unit_cost[open_kind], now - unit_start);
        link_cycles += now - unit_start;
        open_kind = -1;
    }
}

static void close_tick(uint32_t now)
{
    if (!ticked) return;
    ticked = 0;
    add(&tick_cost, now - poll_start);
    link_cycles += now - poll_start;
}

static uint8_t radio_receive(void *ctx, uint8_t *buf)
{
    uint32_t now = cycles();
    payload *slot;
    uint8_t n;
    (void)ctx;
    close_tick(now);
    close_unit(now);
    arrivals(now);
    if (fifo_count == 0) return 0;
    slot = &fifo[fifo_head];
    fifo_head = (uint8_t)((fifo_head + 1) % FIFO_DEPTH);
    fifo_count--;
    memcpy(buf, slot->data, slot->n);
    n = slot->n;
    delivered[slot->kind]++;
    open_kind = (int8_t)slot->kind;
    unit_start = cycles();
    return n;
}

static void radio_send(void *ctx, const uint8_t *frame, uint8_t n)
{
    (void)ctx;
    (void)frame;
    (void)n;
    /* t3_link_next_frame ran since the motors were set: the frame's cost. */
    add(seal_tick ? &seal_cost : &telemetry_cost, cycles() - tick_fn_start);
}

static void motors(void *ctx, uint8_t driving, double v, double omega, t3_pose *pose)
{
    uint32_t now = cycles();
    /* The tick's schedule: next_tick_ms, moved on only after this tick. */
    uint32_t due = robot.next_tick_ms * CYCLES_PER_MS;
    (void)ctx;
    (void)driving;
    add(&drive_cost, now - poll_start);
    add(&late, now > due ? now - due : 0);
    if (now > due + 2UL * CYCLES_PER_MS) late_2ms++;
    if (robot.link.failsafe) {
        latched_ticks++;
        latched_moving += v != 0.0 || omega != 0.0;
    } else if (release_seen) {
        released_moving += v != 0.0 || omega != 0.0;
    }
    if (v != 0.0 || omega != 0.0) {
        if (!failsafe_seen) moving_ticks++;
    } else if (failsafe_seen && !zero_seen) {
        zero_seen = 1;
        zero_tick = robot.ticks + 1;     /* this tick, counted as t3_robot_tick will */
    }
    seal_tick = robot.link.tick % T3_BLOCK_FRAMES == 0;
    ticked = 1;
    t3_pose_from_si(pose, 0.0, 0.0, 0.0, v, omega);
    tick_fn_start = cycles();
}

/* ---- main ------------------------------------------------------------------------------ */
static void report_stat_P(const char *name_P, const stat *s)
{
    put_named(name_P, PSTR("_max"), s->max);
    put_named(name_P, PSTR("_n"), s->n);
    put_named(name_P, PSTR("_total"), s->total);
}

#define report_stat(name, s) report_stat_P(PSTR(name), s)

/* One HMAC-SHA256 of a command's MAC input with the expanded key: a SYNC's, the longer
 * (27 bytes: 'C', robot id, epoch, counter, echo tick, the body less its MAC). */
static void __attribute__((noinline)) measure_hmac(void)
{
    uint8_t msg[27], mac[T3_SHA256_DIGEST];
    uint32_t start;
    memset(msg, 0x5A, sizeof msg);
    start = cycles();
    t3_hmac(&robot.link.key, msg, sizeof msg, mac);
    put_value("hmac_command", cycles() - start);
}

/* The attacker's SYNC template: a well-formed SYNC under a key that is not the link's. */
static void __attribute__((noinline)) make_forgery(void)
{
    uint8_t key[32], frame[T3_WIRE_MAX];
    t3_hmac_key wrong;
    memcpy_P(key, WRONG_KEY, sizeof key);
    t3_hmac_init(&wrong, key, sizeof key);
    forged_len = (uint8_t)(t3_cobs_decode(frame + 1, t3_encode_command(
        T3_KIND_SYNC, 1, robot.link.epoch, 0, 1000, 0, 0, &wrong, 0, frame) - 2, forged_raw) -
        T3_CRC_LEN);
}

int main(void)
{
    static const char name_0[] PROGMEM = "genuine", name_1[] PROGMEM = "forged",
                      name_2[] PROGMEM = "stale", name_3[] PROGMEM = "malformed";
    static const char *const kind_names[KINDS] = {name_0, name_1, name_2, name_3};
    t3_transport radio = {radio_receive, radio_send, NULL, 1, robot_ms};
    uint32_t start, elapsed;
    uint8_t key[32];
    int init;
    uint8_t k;

    UBRR0 = 0;                               /* 2 Mbaud (U2X): the report, not the link */
    UCSR0A = 1 << U2X0;
    UCSR0B = 1 << TXEN0;
    UCSR0C = (1 << UCSZ01) | (1 << UCSZ00);
    TCCR1A = 0;
    TIMSK1 = 1 << TOIE1;
    TCCR1B = 1 << CS10;
    sei();

    start = cycles();
    _delay_ms(10);
    elapsed = cycles() - start;
    put_value("scenario", T3_SCENARIO);
    put_value("delay_10ms", elapsed);

    memcpy_P(key, KEY, sizeof key);
    init = t3_link_init(&robot.link, key, sizeof key, 1, 0, fixed_epoch, NULL,
                        T3_COMMAND_TIMEOUT_MS);
    put_value("init_ok", init == 0);
    t3_wipe(key, sizeof key);
    measure_hmac();
    make_forgery();

    t3_robot_init(&robot, &radio, motors, NULL, 1.0, 3.0, 1.0, 5.0, 0, 20);
    put_value("loop_start_ms", robot.next_tick_ms - 20);
    put_value("end_ms", END_MS);
    for (;;) {
        uint32_t now = cycles();
        if (now >= END_MS * CYCLES_PER_MS) break;
        poll_start = now;
        t3_robot_poll(&robot);
        now = cycles();
        close_tick(now);
        close_unit(now);
        if (robot.link.failsafe && !failsafe_seen) {
            failsafe_seen = 1;
            failsafe_tick = robot.ticks;
        }
        if (failsafe_seen && !robot.link.failsafe && !release_seen) {
            release_seen = 1;
            release_tick = robot.ticks;
        }
    }
    elapsed = cycles();
    {
        int16_t v, omega;
        start = cycles();
        t3_link_drive(&robot.link, elapsed / CYCLES_PER_MS, &v, &omega);
        put_value("drive_call", cycles() - start);
    }
    for (k = 0; k < KINDS; ++k) {
        report_stat_P(kind_names[k], &unit_cost[k]);
        put_named(kind_names[k], PSTR("_lost"), radio_lost[k]);
        put_named(kind_names[k], PSTR("_delivered"), delivered[k]);
    }
    report_stat("tick", &tick_cost);
    report_stat("drive", &drive_cost);
    report_stat("telemetry", &telemetry_cost);
    report_stat("seal", &seal_cost);
    report_stat("late", &late);
    put_value("late_over_2ms", late_2ms);
    put_value("elapsed", elapsed);
    put_value("link_cycles", link_cycles);
    put_value("ticks", robot.ticks);
    put_value("late_ticks", robot.late_ticks);
    put_value("capped", robot.capped);
    put_value("guarded", robot.guarded);
    put_value("moving_ticks", moving_ticks);
    put_value("failsafe_seen", failsafe_seen);
    put_value("failsafe_tick", failsafe_tick);
    put_value("zero_seen", zero_seen);
    put_value("zero_tick", zero_tick);
    put_value("latched_ticks", latched_ticks);
    put_value("latched_moving", latched_moving);
    put_value("release_seen", release_seen);
    put_value("release_tick", release_tick);
    put_value("released_moving", released_moving);
    put_value("trickle_burst_ms", TRICKLE_BURST_MS);
    put_value("trickle_hold_ms", TRICKLE_HOLD_MS);
    put_value("trickle_stop_ms", TRICKLE_STOP_MS);
    put_value("failsafe_held", robot.link.counts.failsafe_held);
    put_value("accepted", robot.link.counts.accepted);
    put_value("mac_errors", robot.link.counts.mac_errors);
    put_value("stale", robot.link.counts.stale);
    put_value("malformed", robot.link.counts.malformed);
    put_value("crc_errors", robot.link.counts.crc_errors);
    put_value("failsafe_trips", robot.link.counts.failsafe_trips);
    put_value("watchdog_stops", robot.link.counts.watchdog_stops);
    put_value("unsynced", robot.link.counts.unsynced);
    put_value("dropped", robot.link.counts.dropped);
    put_text_P(PSTR("T3 end\n"));
    while (!(UCSR0A & (1 << UDRE0))) {}
    _delay_ms(1);
    cli();
    sleep_cpu();
    return 0;
}
