/* The HAL of the native board program: the registers of the native <avr/io.h> and the
 * sensor and actuator variables of hal.h are plain memory. The board program's plant
 * (board_native.c) writes the sensor variables before each tick; the actuator outputs
 * land in the OCR and PORT bytes as on the chip, and nobody reads them. */
#include "hal.h"

volatile uint8_t native_reg_SREG, native_reg_MCUSR;
volatile uint8_t native_reg_GPIOR0, native_reg_GPIOR1, native_reg_GPIOR2;
volatile uint8_t native_reg_PORTB, native_reg_PORTC, native_reg_PORTD;
volatile uint8_t native_reg_PINB, native_reg_PINC, native_reg_PIND;
volatile uint8_t native_reg_DDRB, native_reg_DDRC, native_reg_DDRD;
volatile uint8_t native_reg_OCR0A, native_reg_OCR0B, native_reg_OCR2A, native_reg_OCR2B;

volatile uint8_t hal_encoder_errors;
volatile uint8_t hal_pwm_sink[2 * ARMLOOP_N_JOINTS];
#if RT_N_QUAD > 0
volatile int32_t hal_quad_count[RT_N_QUAD];
#endif
#if RT_N_POT > 0
volatile uint16_t hal_pot_raw[RT_N_POT];
#endif

void hal_init(void)
{
}

uint8_t hal_sensors_ready(void)
{
    return 1;
}
