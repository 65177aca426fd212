/* The control tick's vector, Timer1 compare A (the tick itself is rt_tick, in the
 * generic runtime/isr.c).
 *
 * The vector (naked) writes span id RT_SPAN_TICK to GPIOR0 as its first instruction
 * and to GPIOR1 just before reti, so simavr's cycle runner measures the whole
 * interrupt, register saves included; between them the call-clobbered registers are
 * saved by hand around a plain call of rt_tick (which saves what it uses of the rest).
 *
 * Its own file, named to come right after isr.c: the firmware's sources reach the
 * link-time optimiser in file-name order, and this keeps its input in the order that
 * gives the hand-tuned tick's code. */
#include <avr/interrupt.h>
#include <avr/io.h>

#include "runtime.h"

/* simavr span of the whole tick interrupt (hil/runtime_sim.py SPAN_TICK). */
#define RT_SPAN_TICK 1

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
