/* Native stand-in for <avr/io.h>: the registers the runtime touches are plain bytes
 * (firmware/native/hal_native.c), so the unchanged runtime sources compile for the
 * host. Timer1 is the board program's virtual clock: no cycle stamp (0) and never an
 * overrun, because a native tick runs to completion before the next one is due. */
#ifndef ARMLOOP_NATIVE_AVR_IO_H
#define ARMLOOP_NATIVE_AVR_IO_H

#include <stdint.h>

#define _BV(bit) (1u << (bit))
#define _SFR_IO_ADDR(reg) 0

/* MCUSR bits */
#define PORF 0
#define EXTRF 1
#define BORF 2
#define WDRF 3

extern volatile uint8_t native_reg_SREG, native_reg_MCUSR;
extern volatile uint8_t native_reg_GPIOR0, native_reg_GPIOR1, native_reg_GPIOR2;
extern volatile uint8_t native_reg_PORTB, native_reg_PORTC, native_reg_PORTD;
extern volatile uint8_t native_reg_PINB, native_reg_PINC, native_reg_PIND;
extern volatile uint8_t native_reg_DDRB, native_reg_DDRC, native_reg_DDRD;
extern volatile uint8_t native_reg_OCR0A, native_reg_OCR0B, native_reg_OCR2A, native_reg_OCR2B;

#define SREG native_reg_SREG
#define MCUSR native_reg_MCUSR
#define GPIOR0 native_reg_GPIOR0
#define GPIOR1 native_reg_GPIOR1
#define GPIOR2 native_reg_GPIOR2
#define PORTB native_reg_PORTB
#define PORTC native_reg_PORTC
#define PORTD native_reg_PORTD
#define PINB native_reg_PINB
#define PINC native_reg_PINC
#define PIND native_reg_PIND
#define DDRB native_reg_DDRB
#define DDRC native_reg_DDRC
#define DDRD native_reg_DDRD
#define OCR0A native_reg_OCR0A
#define OCR0B native_reg_OCR0B
#define OCR2A native_reg_OCR2A
#define OCR2B native_reg_OCR2B

/* Timer1 of the virtual clock (see timer.h for the AVR versions). */
static inline uint16_t timer_count(void)
{
    return 0;
}

static inline uint8_t timer_tick_pending(void)
{
    return 0;
}

static inline void timer_tick_irq_off(void)
{
}

static inline void timer_tick_irq_on(void)
{
}

#endif
