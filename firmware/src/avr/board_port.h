/* AVR port of the board interface (board.h): Timer1 is the tick timer and its count
 * the cycle stamp, the I/O is the ATmega's ports, pin-change interrupts and ADC
 * (hal_encoder.c, hal_pwm.c), the rest avr-libc's. Every call is a macro or a static
 * inline function: the tick is built as if written against the registers. */
#ifndef ARMLOOP_AVR_BOARD_PORT_H
#define ARMLOOP_AVR_BOARD_PORT_H

#include <stdint.h>

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <util/atomic.h>

#include "hal_drive.h"
#include "timer.h"

#if _BV(PORF) != BOARD_RESET_POWER_ON || _BV(EXTRF) != BOARD_RESET_EXTERNAL || \
    _BV(BORF) != BOARD_RESET_BROWN_OUT || _BV(WDRF) != BOARD_RESET_WATCHDOG
#error "BOARD_RESET_* must be the MCUSR bits"
#endif

typedef uint8_t board_irq_t;

#define board_irq_off() cli()
#define board_irq_on() sei()
#define board_irq_save() ((board_irq_t)SREG)
#define board_irq_restore(s) (SREG = (s))
#define BOARD_ATOMIC ATOMIC_BLOCK(ATOMIC_RESTORESTATE)

#define board_watchdog_kick() wdt_reset()

/* The level (0/1) of digital input pin `bit` of port `port` (a letter: B, C, D, ...). */
#define BOARD_PIN_READ(port, bit) ((uint8_t)((PIN##port >> (bit)) & 1u))

/* Timer1 (timer.h): counts since the compare match, prescaler counts per cycle. */
#define BOARD_STAMP_SHIFT RT_TIMER1_SHIFT
#define board_stamp() timer_count()
#define board_tick_pending() timer_tick_pending()
#define board_tick_irq_off() timer_tick_irq_off()
#define board_tick_irq_on() timer_tick_irq_on()

/* Span markers for simavr's cycle runner (GPIOR0 opens span id, GPIOR1 closes it). */
#define board_mark_begin(id) (GPIOR0 = (id))
#define board_mark_end(id) (GPIOR1 = (id))

/* Sink for the outputs of joints that have no PWM pin (benches): same code, same cost. */
extern volatile uint8_t hal_pwm_sink[];
/* Every joint's duty to its OCR and direction pin (the generated RT_WRITE_ACTUATORS). */
#define board_write_actuators(d) RT_WRITE_ACTUATORS(d)

#endif
