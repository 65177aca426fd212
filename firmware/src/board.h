/* The board interface: everything the generic runtime (tick, safety, queue) asks of
 * the chip. Each port implements it in its folder beside this file: src/avr/ (the
 * ATmega328P and ATmega2560) and src/native/ (the host board program).
 *
 * Hot-path calls are macros or static inline functions of the port's header, so the
 * tick compiles to the same instructions as code written for the chip directly.
 *
 *   board_irq_off(), board_irq_on()       mask / unmask every interrupt
 *   board_irq_save(), board_irq_restore(s) the mask state (board_irq_t) around a section
 *   BOARD_ATOMIC { ... }                   a block with interrupts off, state restored
 *   board_stamp()                          tick timer counts since the tick's start
 *                                          (interrupts off); cycles = counts << BOARD_STAMP_SHIFT
 *   board_tick_pending()                   the next tick is already due (nonzero)
 *   board_tick_irq_off(), _on()            mask / unmask the tick's own interrupt
 *   board_watchdog_kick()                  feed the watchdog
 *   BOARD_ROM, board_rom_*                 constant tables in flash (board_rom.h)
 *   BOARD_RESET_*                          the reset cause bits (rt_safety_init)
 *
 * Sensors and actuators are in hal.h (runtime/): hal_init, hal_sensors_ready, and the
 * macros HAL_READ_SENSORS / HAL_WRITE_ACTUATORS built on the port's
 * board_write_actuators. The UART rings are link/uart.h. */
#ifndef ARMLOOP_BOARD_H
#define ARMLOOP_BOARD_H

#include <stdint.h>

#include "board_rom.h"

/* Reset cause (rt_safety_init's argument, reported in the status): the ATmega's MCUSR. */
#define BOARD_RESET_POWER_ON 0x01u
#define BOARD_RESET_EXTERNAL 0x02u
#define BOARD_RESET_BROWN_OUT 0x04u
#define BOARD_RESET_WATCHDOG 0x08u

#if defined(__AVR__)
#include "avr/board_port.h"
#else
#include "native/board_port.h"
#endif

#endif
