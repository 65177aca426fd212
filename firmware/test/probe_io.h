/* What the AVR test programs share: polled output on UART0 (the rig captures it) and
 * the xorshift32 generator whose sequence the host reproduces to check the results.
 * A program may define PROBE_RNG_SEED before including this. */
#ifndef ARMLOOP_TEST_PROBE_IO_H
#define ARMLOOP_TEST_PROBE_IO_H

#include <stdint.h>

#include <avr/io.h>

#ifndef PROBE_RNG_SEED
#define PROBE_RNG_SEED 0x2545F491u
#endif

/* UART0 transmit only, 1 Mbaud at 16 MHz (double speed). */
static inline void probe_uart_init(void)
{
    UCSR0A = _BV(U2X0);
    UBRR0 = 1; /* 16 MHz / (8 * (1 + 1)) = 1 Mbaud */
    UCSR0B = _BV(TXEN0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
}

static inline void tx(uint8_t b)
{
    while (!(UCSR0A & _BV(UDRE0))) {
    }
    UDR0 = b;
}

static inline void tx_bytes(const void *p, uint16_t n)
{
    const uint8_t *b = p;
    while (n--) {
        tx(*b++);
    }
}

/* The end record 'E', sent out completely, then the end of the run (GPIOR2 = 0). */
static inline __attribute__((noreturn)) void probe_finish(void)
{
    while (!(UCSR0A & _BV(UDRE0))) {
    }
    UCSR0A = _BV(U2X0) | _BV(TXC0); /* clear the stale transmit-complete flag */
    tx('E');
    while (!(UCSR0A & _BV(TXC0))) {
    }
    GPIOR2 = 0;
    for (;;) {
    }
}

/* The state of the program's xorshift32 sequence (a program may save and restore it to
 * replay the sequence). */
static uint32_t rng_state __attribute__((unused)) = PROBE_RNG_SEED;

/* The next value of the sequence (shifts 13, 17, 5). */
static inline uint32_t rng32(void)
{
    uint32_t x = rng_state;
    x ^= x << 13;
    x ^= x >> 17;
    x ^= x << 5;
    rng_state = x;
    return x;
}

#endif
