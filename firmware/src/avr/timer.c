/* Timer1: CTC set-up and the control tick's vector; see timer.h. */
#include "timer.h"

#include <avr/interrupt.h>
#include <avr/io.h>

#include "runtime.h"

/* simavr span of the whole tick interrupt (hil/runtime_sim.py SPAN_TICK). */
#define RT_SPAN_TICK 1

void timer_init(void)
{
    TCCR1A = 0;
    TCCR1B = 0;
    TCNT1 = 0;
    OCR1A = ARMLOOP_TIMER1_TOP;
    TIFR1 = _BV(OCF1A); /* writing one clears a stale flag */
    TIMSK1 = _BV(OCIE1A);
    /* WGM12: CTC with TOP = OCR1A; the clock select starts the count. */
    TCCR1B = (uint8_t)(_BV(WGM12) | (ARMLOOP_TIMER1_CS_BITS & 0x07u));
}

/* The vector: span id RT_SPAN_TICK to GPIOR0 as its first instruction and to GPIOR1
 * just before reti, so simavr's cycle runner measures the whole interrupt, register
 * saves included; between them, span marker first, the call-clobbered registers saved by hand around
 * a plain call of rt_tick (which saves what it uses of the rest), marker, reti. */
ISR(TIMER1_COMPA_vect, ISR_NAKED)
{
    __asm__ __volatile__(
        "push r24\n\t"
        "ldi r24, %[id]\n\t"
        "out %[g0], r24\n\t"
        "in r24, __SREG__\n\t"
        "push r24\n\t"
#ifdef __AVR_HAVE_RAMPZ__
        "in r24, __RAMPZ__\n\t"
        "push r24\n\t"
#endif
        "push r0\n\t"
        "push r1\n\t"
        "clr __zero_reg__\n\t"
        "push r18\n\t"
        "push r19\n\t"
        "push r20\n\t"
        "push r21\n\t"
        "push r22\n\t"
        "push r23\n\t"
        "push r25\n\t"
        "push r26\n\t"
        "push r27\n\t"
        "push r30\n\t"
        "push r31\n\t"
        "call rt_tick\n\t"
        "pop r31\n\t"
        "pop r30\n\t"
        "pop r27\n\t"
        "pop r26\n\t"
        "pop r25\n\t"
        "pop r23\n\t"
        "pop r22\n\t"
        "pop r21\n\t"
        "pop r20\n\t"
        "pop r19\n\t"
        "pop r18\n\t"
        "pop r1\n\t"
        "pop r0\n\t"
#ifdef __AVR_HAVE_RAMPZ__
        "pop r24\n\t"
        "out __RAMPZ__, r24\n\t"
#endif
        "pop r24\n\t"
        "out __SREG__, r24\n\t"
        "ldi r24, %[id]\n\t"
        "out %[g1], r24\n\t"
        "pop r24\n\t"
        "reti\n\t"
        :
        : [id] "M"(RT_SPAN_TICK), [g0] "I"(_SFR_IO_ADDR(GPIOR0)), [g1] "I"(_SFR_IO_ADDR(GPIOR1)));
}
