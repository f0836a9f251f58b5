/*
 * robot_main: the robot's firmware for a bare ATmega328P at 16 MHz, the one the simulated
 * chip runs (firmware/sim/t3sim.c; built by `python3 tools/firmware.py sim-build`).
 *
 * The robot loop is the sketch's (t3_robot.h) with the link on UART0 (9600 baud) in place
 * of the NRF24L01 (the laptop's serial_bridge talks to it through simavr's pty: the same
 * bytes as over the t3bridge relay) and a "plant port" in place of the motors and the
 * encoders: each tick the applied speeds go out through the general purpose I/O registers
 * GPIOR1/GPIOR0 and the pose of the simulated unicycle comes back through GPIOR2 (the
 * simulator's part; on a real board these are the motor PWM and the odometry).
 *
 * What the sketch does at boot and on failure, the same way: the motors (here the plant
 * port) at zero before anything else, the hardware watchdog (60 ms; reset each tick), the
 * link's init checked (a failure stops here with the motors off and a blink code on the
 * LED, PB5: 3 blinks, a pause, again), the boot counter and the epoch entropy
 * (t3_robot_entropy, watchdog-timer jitter).
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <string.h>
#include <util/delay.h>

#include "link_key.h"   /* T3_LINK_KEY[]: tools/firmware.py key-header */
#include "t3_robot.h"

/* The robot's limits (tools/firmware.py sim-build sets them from the scenario; these are
 * t3robot_host's defaults: the link's full range, no acceleration limit). */
#ifndef T3_SIM_V_MAX
#define T3_SIM_V_MAX 1.27
#endif
#ifndef T3_SIM_OMEGA_MAX
#define T3_SIM_OMEGA_MAX 3.175
#endif
#ifndef T3_SIM_A_MAX
#define T3_SIM_A_MAX 0.0
#endif
#ifndef T3_SIM_ALPHA_MAX
#define T3_SIM_ALPHA_MAX 0.0
#endif
/* UART0: 103 without U2X is 9600 baud (the t3bridge relay's serial leg, 1.04 ms a byte);
 * 16 with U2X is 115200 (a frame in 1.5 ms: about the in-process Python emulator, which
 * writes its frames to the pty at once). */
#ifndef T3_SIM_UBRR
#define T3_SIM_UBRR 103
#endif
#ifndef T3_SIM_U2X
#define T3_SIM_U2X 0
#endif
#ifndef T3_ROBOT_ID
#define T3_ROBOT_ID 0
#endif

/* Faults for the tests (test_firmware_avr): a key length t3_link_init refuses, and a tick
 * after which the firmware hangs (the hardware watchdog must reset the chip). */
#ifndef T3_SIM_KEY_LEN
#define T3_SIM_KEY_LEN sizeof T3_LINK_KEY
#endif
#ifndef T3_SIM_HANG_AT_TICK
#define T3_SIM_HANG_AT_TICK 0
#endif

#define PORT_STEP 1         /* GPIOR0: the speeds in GPIOR1 are the tick's */
#define PORT_BOOT 2         /* GPIOR0: the firmware started (after a reset too) */
#define PORT_HALT 3         /* GPIOR0: init failed, halted with the motors off */
#define PORT_EPOCH 4        /* GPIOR0: GPIOR1 had the boot count, the epoch (u32 LE each) and
                             * how many entropy samples the watchdog's interrupt took */
#define PORT_COUNTERS 5     /* GPIOR0: GPIOR1 had the addresses of the link's counters and of
                             * the loop's (u16 LE each) and sizeof(t3_counts), for the
                             * harness's statistics (it reads them from RAM at its exit) */

/* ---- clock: Timer2, 1 ms ----------------------------------------------------------- */
static volatile uint32_t ms;

ISR(TIMER2_COMPA_vect) { ms++; }

static uint32_t now_ms(void *ctx)
{
    uint32_t t;
    uint8_t sreg = SREG;
    (void)ctx;
    cli();
    t = ms;
    SREG = sreg;
    return t;
}

/* ---- UART0 at 9600 baud, interrupt driven ------------------------------------------ */
#define RING 64
static volatile uint8_t rx[RING], tx[RING];
static volatile uint8_t rx_head, rx_tail, tx_head, tx_tail;

ISR(USART_RX_vect)
{
    uint8_t byte = UDR0, next = (uint8_t)((rx_head + 1) % RING);
    if (next != rx_tail) {        /* full: the byte is lost, as a radio FIFO drops */
        rx[rx_head] = byte;
        rx_head = next;
    }
}

ISR(USART_UDRE_vect)
{
    if (tx_tail == tx_head) {
        UCSR0B &= (uint8_t)~(1 << UDRIE0);
        return;
    }
    UDR0 = tx[tx_tail];
    tx_tail = (uint8_t)((tx_tail + 1) % RING);
}

/* A unit: the bytes up to and including the first delimiter (at most one frame). */
static uint8_t uart_receive(void *ctx, uint8_t *buf)
{
    uint8_t n = 0;
    (void)ctx;
    while (n < T3_ROBOT_UNIT && rx_tail != rx_head) {
        uint8_t byte = rx[rx_tail];
        rx_tail = (uint8_t)((rx_tail + 1) % RING);
        buf[n++] = byte;
        if (byte == 0) break;
    }
    return n;
}

static void uart_send(void *ctx, const uint8_t *frame, uint8_t n)
{
    uint8_t i;
    (void)ctx;
    for (i = 0; i < n; ++i) {
        uint8_t next = (uint8_t)((tx_head + 1) % RING);
        if (next == tx_tail) break;     /* a frame that does not fit is cut (CRC fails) */
        tx[tx_head] = frame[i];
        tx_head = next;
    }
    UCSR0B |= 1 << UDRIE0;
}

static t3_robot robot;

/* ---- the plant port ----------------------------------------------------------------- */
static void port_bytes(const void *data, uint8_t n)
{
    const uint8_t *p = (const uint8_t *)data;
    while (n--) GPIOR1 = *p++;
}

static void motors(void *ctx, uint8_t driving, double v, double omega, t3_pose *pose)
{
    float speeds[2], state[3];
    uint8_t *p = (uint8_t *)state, i;
    (void)ctx;
    speeds[0] = (float)v;
    speeds[1] = (float)omega;
    GPIOR1 = driving;
    port_bytes(speeds, sizeof speeds);
    GPIOR0 = PORT_STEP;
    for (i = 0; i < sizeof state; ++i) p[i] = GPIOR2;
    t3_pose_from_si(pose, state[0], state[1], state[2], v, omega);
    wdt_reset();     /* the tick ran: the watchdog's 60 ms start again */
    if (T3_SIM_HANG_AT_TICK && robot.ticks + 1 == T3_SIM_HANG_AT_TICK) for (;;) {}
}

static void motors_off(void)
{
    float zero[2] = {0.0f, 0.0f};
    GPIOR1 = 0;
    port_bytes(zero, sizeof zero);
}

/* ---- boot --------------------------------------------------------------------------- */


static void halt(uint8_t blinks)
{
    motors_off();
    GPIOR0 = PORT_HALT;
    wdt_disable();
    cli();
    DDRB |= 1 << PB5;
    for (;;) {
        uint8_t i;
        for (i = 0; i < blinks; ++i) {
            PORTB |= 1 << PB5;
            _delay_ms(200);
            PORTB &= (uint8_t)~(1 << PB5);
            _delay_ms(200);
        }
        _delay_ms(1000);
    }
}

int main(void)
{
    t3_transport uart = {uart_receive, uart_send, NULL, 0, now_ms};
    int init;
    /* A watchdog reset leaves the watchdog running at 16 ms: stop it first (the start-up
     * code before main takes well under a millisecond on this chip). */
    MCUSR = 0;
    wdt_disable();
    motors_off();                      /* before anything else, after any reset */
    GPIOR0 = PORT_BOOT;
    UCSR0A = T3_SIM_U2X ? 1 << U2X0 : 0;
    UBRR0 = T3_SIM_UBRR;               /* 9600 8N1 at 16 MHz by default */
    UCSR0B = (1 << RXEN0) | (1 << TXEN0) | (1 << RXCIE0);
    UCSR0C = (1 << UCSZ01) | (1 << UCSZ00);
    TCCR2A = 1 << WGM21;               /* CTC, /64, 250 counts: 1 ms */
    TCCR2B = 1 << CS22;
    OCR2A = 249;
    TIMSK2 = 1 << OCIE2A;
    {
        /* The key from flash into a buffer that is wiped after init: no raw key in RAM. */
        uint8_t key[sizeof T3_LINK_KEY], entropy[T3_ENTROPY], from_watchdog;
        t3_eeprom eeprom;
        from_watchdog = t3_robot_entropy(entropy);   /* interrupts off: it takes the watchdog's */
        wdt_enable(WDTO_60MS);
        t3_robot_avr_eeprom(&eeprom, 0);
        memcpy_P(key, T3_LINK_KEY, sizeof key);
        init = t3_robot_start(&robot, key, T3_SIM_KEY_LEN, T3_ROBOT_ID, &eeprom, entropy,
                              T3_COMMAND_TIMEOUT_MS);
        t3_wipe(key, sizeof key);
        t3_wipe(entropy, sizeof entropy);
        if (init == 0) {
            /* For the harness: this boot's epoch (sent in the ANNOUNCE anyway). */
            port_bytes(&robot.boot_count, sizeof robot.boot_count);
            port_bytes(&robot.link.epoch, sizeof robot.link.epoch);
            GPIOR1 = from_watchdog;
            GPIOR0 = PORT_EPOCH;
        }
    }
    sei();
    if (init != 0) halt(3);
    t3_robot_init(&robot, &uart, motors, NULL, T3_SIM_V_MAX, T3_SIM_OMEGA_MAX, T3_SIM_A_MAX,
                  T3_SIM_ALPHA_MAX, 0, 20);
    {
        uint16_t where[2];
        uint8_t size = sizeof robot.link.counts;
        where[0] = (uint16_t)&robot.link.counts;
        where[1] = (uint16_t)&robot.ticks;
        port_bytes(where, sizeof where);
        GPIOR1 = size;
        GPIOR0 = PORT_COUNTERS;
    }
    set_sleep_mode(SLEEP_MODE_IDLE);
    for (;;) {
        uint32_t polled = now_ms(NULL);
        t3_robot_poll(&robot);
        /* Nothing received: sleep until the next interrupt (the 1 ms clock at the latest,
         * a received byte sooner).  Idle sleep keeps the timers, the UART and the watchdog
         * running; it saves power on a board and makes the simulated chip cheap to run
         * (simavr skips the sleeping cycles).  Not when the clock moved on since the poll
         * began: its interrupt may have come after the poll read the time (woken by the
         * UART just before it), and the next wake-up would then run a due tick 1 ms late
         * (seen in simavr: one tick in 20, 21 ms after the one before). */
        cli();
        if (rx_tail == rx_head && ms == polled) {
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}
