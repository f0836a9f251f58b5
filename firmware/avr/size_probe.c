/*
 * size_probe: a bare-metal robot main loop on the ATmega328P, only for measuring what the
 * t3link library costs in flash and RAM (python3 tools/firmware.py avr-size).
 *
 * It does what the robot sketch does, without the Arduino core and RF24: the key from
 * EEPROM, epochs from an EEPROM boot counter, UART bytes into t3_link_feed, every 20 ms t3_link_drive to two PWM outputs,
 * float dead-reckoning odometry from the applied command, and t3_link_next_frame out of
 * the UART.  Never flashed to a robot.
 */
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <math.h>

#include "t3link.h"

static volatile uint32_t ticks_ms;

ISR(TIMER0_COMPA_vect) { ticks_ms++; }

static uint32_t millis_now(void)
{
    uint32_t t;
    cli();
    t = ticks_ms;
    sei();
    return t;
}

static void uart_put(uint8_t byte)
{
    while (!(UCSR0A & (1 << UDRE0))) {}
    UDR0 = byte;
}

static t3_link link;

/* docs/protocol.md 7.2: the boot counter is incremented and written before its epoch is
 * used (the key is already expanded in link.key when the link asks). */
static uint32_t boot_epoch(void *ctx)
{
    uint32_t *address = (uint32_t *)ctx;
    uint32_t boots = eeprom_read_dword(address) + 1;
    eeprom_write_dword(address, boots);
    return t3_epoch_from_boot_count(&link.key, boots);
}

int main(void)
{
    uint8_t key[32];
    uint32_t next = 20;
    float x = 0.0f, y = 0.0f, theta = 0.0f;
    /* 9600 8N1 at 16 MHz (UBRR 103), 1 ms timer, PWM on OC1A/OC1B. */
    UBRR0 = 103;
    UCSR0B = (1 << RXEN0) | (1 << TXEN0);
    UCSR0C = (1 << UCSZ01) | (1 << UCSZ00);
    TCCR0A = (1 << WGM01);
    TCCR0B = (1 << CS01) | (1 << CS00);
    OCR0A = 249;
    TIMSK0 = (1 << OCIE0A);
    TCCR1A = (1 << COM1A1) | (1 << COM1B1) | (1 << WGM10);
    TCCR1B = (1 << CS11);
    sei();
    eeprom_read_block(key, (const void *)0, sizeof key);
    t3_link_init(&link, key, sizeof key, 1, boot_epoch, (void *)64, T3_COMMAND_TIMEOUT_MS);
    for (;;) {
        if (UCSR0A & (1 << RXC0)) {
            t3_command cmd;
            t3_link_feed(&link, UDR0, millis_now(), &cmd);
        }
        if ((int32_t)(millis_now() - next) >= 0) {
            int16_t v, w;
            uint8_t frame[T3_WIRE_MAX];
            t3_pose pose;
            size_t n, i;
            next += 20;
            t3_link_drive(&link, next, &v, &w);
            OCR1A = (uint8_t)(128 + v / 8);
            OCR1B = (uint8_t)(128 + w / 8);
            x += 0.02f * 0.001f * v * cosf(theta);
            y += 0.02f * 0.001f * v * sinf(theta);
            theta += 0.02f * 0.001f * w;
            t3_pose_from_si(&pose, x, y, theta, 0.001 * v, 0.001 * w);
            n = t3_link_next_frame(&link, &pose, frame);
            for (i = 0; i < n; ++i) uart_put(frame[i]);
        }
    }
}
