/* A small firmware for testing the rig (ATmega328P, 16 MHz), built with avr-gcc
 * in the tests with one of these defines:
 *
 *   (none)      banner, then echo every UART byte back upper-cased
 *   TICK        also a 1 kHz Timer1 compare-A ISR with span markers (id 1), and a
 *               main loop that disables interrupts for a varying time (jitter)
 *   EXIT_AFTER  with TICK: write GPIOR2 = 0 after that many ticks
 *   HANG        with TICK: after 20 ticks, spin with interrupts off
 *   CRASH       after the banner, write past the end of the SRAM
 *   BANNER="x"  the banner text (default "testfw")
 *   STIM        the rig's scripted stimulus read back (stimulus.h): the levels of
 *               PD2/PD4 and PC0/PC1 at reset in stim_rest (PIND & 0x14 | PINC & 0x03);
 *               ADC channels 3 and 5 (AVcc reference) converted once into stim_adc[]
 *               and printed after the banner as "adc=<ch3> <ch5>\n"; quadrature on
 *               PD2/PD4 (A/B) and on PC0/PC1 decoded by pin-change interrupts into
 *               stim_count[0] and [1] (up when A leads B), impossible transitions
 *               counted in stim_errors; every port D edge after the first closes span 3
 *               and opens it again (so span 3 is the time between edges); OCR0A = 0xA5
 *   STIM_EXIT=N with STIM: GPIOR2 = 0 in the interrupt that brings stim_count[0] to N
 *   INPUT       with TICK: the rig's --input pins read back. The tick ISR copies PINB,
 *               PINC and PIND into in_pins[0..2] first thing, before its start marker (so
 *               the rig's --watch at the marker sees what this tick read); the main loop
 *               enables every pull-up of ports B and C and toggles PB5 (an output) at
 *               every tick, writes that must not disturb an externally driven input
 *
 * UART0 at 250000 baud (exact at 16 MHz). The banner line is
 * "<banner> mcusr=<MCUSR at reset, hex>\n". MCUSR is cleared and the watchdog
 * switched off first thing, as a bootloader may leave it running. */
#include <stdint.h>

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>

#ifndef BANNER
#define BANNER "testfw"
#endif

uint8_t reset_cause __attribute__((section(".noinit")));

void early_init(void) __attribute__((naked, used, section(".init3")));
void early_init(void)
{
    reset_cause = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

static void put(char c)
{
    while (!(UCSR0A & _BV(UDRE0))) {
    }
    UDR0 = (uint8_t)c;
}

static void puts_(const char *s)
{
    while (*s) {
        put(*s++);
    }
}

static void hex8(uint8_t v)
{
    static const char d[] = "0123456789abcdef";
    put(d[v >> 4]);
    put(d[v & 15]);
}

#ifdef STIM
volatile int16_t stim_count[2];
volatile uint8_t stim_errors;
volatile uint8_t stim_rest;
volatile uint16_t stim_adc[2];
static uint8_t stim_last[2];
static uint8_t span_open;

/* (old state << 2) | new state, state = (A << 1) | B: +1 along 00 -> 10 -> 11 -> 01, -1
 * back, 2 for both inputs changed at once */
static const int8_t quad_delta[16] = {0, -1, 1, 2, 1, 0, 2, -1, -1, 2, 0, 1, 2, 1, -1, 0};

static void quad_decode(uint8_t k, uint8_t state)
{
    int8_t d = quad_delta[(uint8_t)(stim_last[k] << 2) | state];
    stim_last[k] = state;
    if (d == 2) {
        stim_errors++;
    } else {
        stim_count[k] += d;
    }
}

static uint8_t state_d(void)
{
    uint8_t p = PIND;
    return (uint8_t)((((p >> 2) & 1u) << 1) | ((p >> 4) & 1u));
}

static uint8_t state_c(void)
{
    uint8_t p = PINC;
    return (uint8_t)(((p & 1u) << 1) | ((p >> 1) & 1u));
}

ISR(PCINT2_vect)
{
    quad_decode(0, state_d());
    if (span_open) {
        GPIOR1 = 3;
    }
    GPIOR0 = 3;
    span_open = 1;
#ifdef STIM_EXIT
    if (stim_count[0] == STIM_EXIT) {
        GPIOR2 = 0;
    }
#endif
}

ISR(PCINT1_vect)
{
    quad_decode(1, state_c());
}

static uint16_t adc_read(uint8_t channel)
{
    ADMUX = (uint8_t)(_BV(REFS0) | channel);
    ADCSRA = (uint8_t)(_BV(ADEN) | _BV(ADSC) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0));
    while (ADCSRA & _BV(ADSC)) {
    }
    return ADC;
}
#endif

#ifdef TICK
static volatile uint16_t ticks;
#ifdef INPUT
volatile uint8_t in_pins[3];
#endif

ISR(TIMER1_COMPA_vect)
{
#ifdef INPUT
    in_pins[0] = PINB;
    in_pins[1] = PINC;
    in_pins[2] = PIND;
#endif
    GPIOR0 = 1;
    ticks++;
#ifdef EXIT_AFTER
    if (ticks >= EXIT_AFTER) {
        GPIOR2 = 0;
    }
#endif
    GPIOR1 = 1;
}
#endif

#ifdef STIM
static void dec16(uint16_t v)
{
    char d[5];
    uint8_t n = 0;
    do {
        d[n++] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v);
    while (n) {
        put(d[--n]);
    }
}
#endif

int main(void)
{
#ifdef STIM
    stim_rest = (uint8_t)((PIND & 0x14u) | (PINC & 0x03u));
    stim_last[0] = state_d();
    stim_last[1] = state_c();
#endif
    UBRR0 = 3; /* 16 MHz / (16 * 250000) - 1 */
    UCSR0A = 0;
    UCSR0B = (uint8_t)(_BV(TXEN0) | _BV(RXEN0));
    UCSR0C = (uint8_t)(_BV(UCSZ01) | _BV(UCSZ00));
    puts_(BANNER " mcusr=");
    hex8(reset_cause);
    put('\n');
#ifdef STIM
    stim_adc[0] = adc_read(3);
    stim_adc[1] = adc_read(5);
    OCR0A = 0xA5;
    puts_("adc=");
    dec16(stim_adc[0]);
    put(' ');
    dec16(stim_adc[1]);
    put('\n');
    PCMSK2 = (uint8_t)(_BV(PCINT18) | _BV(PCINT20));
    PCMSK1 = (uint8_t)(_BV(PCINT8) | _BV(PCINT9));
    PCIFR = (uint8_t)(_BV(PCIF2) | _BV(PCIF1));
    PCICR = (uint8_t)(_BV(PCIE2) | _BV(PCIE1));
    sei();
    for (;;) {
    }
#endif
#ifdef CRASH
    while (!(UCSR0A & _BV(TXC0))) {
    }
    *(volatile uint8_t *)(RAMEND + 0x100) = 1;
#endif
#ifdef TICK
#ifdef INPUT
    DDRB = _BV(DDB5);
    PORTB = (uint8_t)~_BV(PORTB5); /* pull-ups on every input of port B */
    PORTC = 0xFF;
#endif
    TCCR1A = 0;
    OCR1A = 1999; /* prescaler 8: 2000 counts = 16000 cycles = 1 ms */
    TIMSK1 = _BV(OCIE1A);
    TCCR1B = (uint8_t)(_BV(WGM12) | _BV(CS11));
    sei();
    {
        uint8_t k = 0;
#ifdef INPUT
        uint16_t seen = 0;
#endif
        for (;;) {
            uint8_t n = (uint8_t)(k++ & 31u);
#ifdef INPUT
            if (ticks != seen) { /* a port write every tick, between the ticks */
                seen = ticks;
                PORTB ^= _BV(PORTB5);
                PORTC = 0xFF;
            }
#endif
#ifdef HANG
            uint16_t now;
            cli();
            now = ticks;
            sei();
            if (now >= 20) {
                cli();
                for (;;) {
                }
            }
#endif
            cli();
            while (n--) { /* a critical section of 0..31 loop turns */
                __asm__ __volatile__("nop");
            }
            sei();
            if (UCSR0A & _BV(RXC0)) {
                uint8_t c = UDR0;
                put((char)(c >= 'a' && c <= 'z' ? c - 32 : c));
            }
        }
    }
#else
    for (;;) {
        if (UCSR0A & _BV(RXC0)) {
            uint8_t c = UDR0;
            put((char)(c >= 'a' && c <= 'z' ? c - 32 : c));
        }
    }
#endif
}
