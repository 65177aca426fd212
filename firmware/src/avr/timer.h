/* Timer1: the control tick, in CTC mode at the model's rate (constants from the
 * generated armloop_model.h), and the on-chip cycle stamp of the ISR.
 *
 * TCNT1 runs from 0 to ARMLOOP_TIMER1_TOP; one count is ARMLOOP_TIMER1_PRESCALER CPU
 * cycles, a power of two, so counts convert to cycles with a shift. */
#ifndef ARMLOOP_RUNTIME_TIMER_H
#define ARMLOOP_RUNTIME_TIMER_H

#include <stdint.h>

#include <avr/io.h>

#include "armloop_model.h"

#if ARMLOOP_TIMER1_PRESCALER == 1
#define RT_TIMER1_SHIFT 0
#elif ARMLOOP_TIMER1_PRESCALER == 8
#define RT_TIMER1_SHIFT 3
#elif ARMLOOP_TIMER1_PRESCALER == 64
#define RT_TIMER1_SHIFT 6
#elif ARMLOOP_TIMER1_PRESCALER == 256
#define RT_TIMER1_SHIFT 8
#elif ARMLOOP_TIMER1_PRESCALER == 1024
#define RT_TIMER1_SHIFT 10
#else
#error "ARMLOOP_TIMER1_PRESCALER must be 1, 8, 64, 256 or 1024"
#endif

#if ARMLOOP_TIMER1_TOP > 65535 || ARMLOOP_TIMER1_TOP < 1
#error "ARMLOOP_TIMER1_TOP must fit Timer1's 16 bits"
#endif

/* Start Timer1 in CTC mode with the compare-A interrupt enabled. */
void timer_init(void);

/* Timer1 counts since the last compare match. Call with interrupts off (16-bit read). */
static inline uint16_t timer_count(void)
{
    return TCNT1;
}

/* A compare match happened since the flag was last cleared (a tick is due). */
static inline uint8_t timer_tick_pending(void)
{
    return (uint8_t)(TIFR1 & _BV(OCF1A));
}

static inline void timer_tick_irq_off(void)
{
    TIMSK1 = (uint8_t)(TIMSK1 & ~_BV(OCIE1A));
}

static inline void timer_tick_irq_on(void)
{
    TIMSK1 = (uint8_t)(TIMSK1 | _BV(OCIE1A));
}

/* CPU cycles from count t0 to count t1 of the same or the next period (wrapped once). */
static inline uint32_t timer_cycles(uint16_t t0, uint16_t t1, uint8_t wrapped)
{
    uint32_t counts = (uint32_t)t1 - t0;
    if (wrapped) {
        counts += (uint32_t)ARMLOOP_TIMER1_TOP + 1u;
    }
    return counts << RT_TIMER1_SHIFT;
}

#endif
