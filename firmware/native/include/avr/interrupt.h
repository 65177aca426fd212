/* Native stand-in for <avr/interrupt.h>. The board program is one thread: the control
 * tick runs between two passes of the main loop, never inside one, so masking
 * interrupts is a no-op. A vector becomes a static inline function that nothing calls,
 * so its body (AVR assembly) is never emitted, at any optimisation level; the board
 * program calls rt_tick() itself. */
#ifndef ARMLOOP_NATIVE_AVR_INTERRUPT_H
#define ARMLOOP_NATIVE_AVR_INTERRUPT_H

#include <avr/io.h>

#define sei() ((void)0)
#define cli() ((void)0)
#define ISR_NAKED
#define ISR(vector, ...) __attribute__((unused)) static inline void native_unused_##vector(void)

#endif
