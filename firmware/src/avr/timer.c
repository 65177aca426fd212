/* Timer1 CTC set-up; see timer.h. */
#include "timer.h"

#include <avr/io.h>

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
