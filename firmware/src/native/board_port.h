/* Native port of the board interface (board.h): the board program (board_native.c) is
 * one thread and runs the control tick between two passes of its main loop, never
 * inside one, so masking interrupts is a no-op. The tick timer is the program's virtual
 * clock: no cycle stamp (0) and never a late tick, because a native tick runs to
 * completion before the next one is due. There is no watchdog, and the actuator
 * outputs go nowhere: the status carries the duties. */
#ifndef ARMLOOP_NATIVE_BOARD_PORT_H
#define ARMLOOP_NATIVE_BOARD_PORT_H

#include <stdint.h>

typedef uint8_t board_irq_t;

#define board_irq_off() ((void)0)
#define board_irq_on() ((void)0)
#define board_irq_save() ((board_irq_t)0)
#define board_irq_restore(s) ((void)(s))
#define BOARD_ATOMIC for (int board_atomic_once_ = 1; board_atomic_once_; board_atomic_once_ = 0)

#define board_watchdog_kick() ((void)0)

/* Digital inputs: the board program's levels, one byte per port letter A..L (hal_native.c). */
extern volatile uint8_t hal_native_pins[12];
#define BOARD_PIN_READ(port, bit) ((uint8_t)((hal_native_pins[(#port)[0] - 'A'] >> (bit)) & 1u))

#define BOARD_STAMP_SHIFT 0
#define board_stamp() ((uint16_t)0)
#define board_tick_pending() ((uint8_t)0)
#define board_tick_irq_off() ((void)0)
#define board_tick_irq_on() ((void)0)

#define board_mark_begin(id) ((void)(id))
#define board_mark_end(id) ((void)(id))

#define board_write_actuators(d) ((void)(d))

#endif
