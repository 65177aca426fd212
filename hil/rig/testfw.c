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

#ifdef TICK
static volatile uint16_t ticks;

ISR(TIMER1_COMPA_vect)
{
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

int main(void)
{
    UBRR0 = 3; /* 16 MHz / (16 * 250000) - 1 */
    UCSR0A = 0;
    UCSR0B = (uint8_t)(_BV(TXEN0) | _BV(RXEN0));
    UCSR0C = (uint8_t)(_BV(UCSZ01) | _BV(UCSZ00));
    puts_(BANNER " mcusr=");
    hex8(reset_cause);
    put('\n');
#ifdef CRASH
    while (!(UCSR0A & _BV(TXC0))) {
    }
    *(volatile uint8_t *)(RAMEND + 0x100) = 1;
#endif
#ifdef TICK
    TCCR1A = 0;
    OCR1A = 1999; /* prescaler 8: 2000 counts = 16000 cycles = 1 ms */
    TIMSK1 = _BV(OCIE1A);
    TCCR1B = (uint8_t)(_BV(WGM12) | _BV(CS11));
    sei();
    {
        uint8_t k = 0;
        for (;;) {
            uint8_t n = (uint8_t)(k++ & 31u);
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
