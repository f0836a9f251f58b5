/*
 * A cycle counter and a UART line printer for the ATmega328P programs of firmware/host
 * that run in simavr (t3_avr_bench.c, t3_avr_secrets.c): Timer1 without prescaler and an
 * overflow count give 32-bit cycles (checked against _delay_ms(10) = 160,000 cycles);
 * UART0 lines appear on simavr's output; done() ends the simulation (cli; sleep).
 */
#ifndef T3_AVR_CYCLES_H
#define T3_AVR_CYCLES_H

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <stdint.h>

static volatile uint16_t cycles_high;

ISR(TIMER1_OVF_vect) { ++cycles_high; }

static void cycles_start(void)
{
    TCCR1A = 0;
    TCCR1B = 1 << CS10;
    TIMSK1 = 1 << TOIE1;
    UBRR0 = 0;                                  /* the fastest UART: simavr prints it all */
    UCSR0A = 1 << U2X0;
    UCSR0B = 1 << TXEN0;
    UCSR0C = 3 << UCSZ00;
    sei();
}

static inline uint32_t cycles_now(void)
{
    uint8_t sreg = SREG;
    uint16_t low, high;
    cli();
    low = TCNT1;
    high = cycles_high;
    if ((TIFR1 & (1 << TOV1)) && low < 0x8000) ++high;   /* an overflow not yet served */
    SREG = sreg;
    return ((uint32_t)high << 16) | low;
}

static void put_char(char c)
{
    while (!(UCSR0A & (1 << UDRE0))) {}
    UDR0 = c;
}

/* "NAME VALUE\n" */
static void put_value(const char *name, uint32_t value)
{
    char digits[11];
    uint8_t n = 0;
    while (*name) put_char(*name++);
    put_char(' ');
    do {
        digits[n++] = (char)('0' + value % 10);
        value /= 10;
    } while (value);
    while (n) put_char(digits[--n]);
    put_char('\n');
}

static void done(void)
{
    while (!(UCSR0A & (1 << TXC0))) {}
    cli();
    sleep_cpu();
}

#endif
