/* The HAL of the native board program (hal.h): the sensor variables are plain memory,
 * which the board program's plant (board_native.c) writes before each tick; the
 * actuator outputs go nowhere (native/board_port.h), the status carries the duties. */
#include "hal.h"

volatile uint8_t hal_encoder_errors;
#if RT_N_QUAD > 0
volatile int32_t hal_quad_count[RT_N_QUAD];
#endif
#if RT_N_POT > 0
volatile uint16_t hal_pot_raw[RT_N_POT];
#endif

volatile uint8_t hal_native_pins[12];

/* Every input at its inactive level. */
#define INPUT_IDLE(port, bit, active)                                                        \
    hal_native_pins[(#port)[0] - 'A'] = (uint8_t)((active)                                  \
        ? hal_native_pins[(#port)[0] - 'A'] & ~(1u << (bit))                                 \
        : hal_native_pins[(#port)[0] - 'A'] | (1u << (bit)));

void hal_init(void)
{
    RT_INPUT_PINS(INPUT_IDLE)
}

uint8_t hal_sensors_ready(void)
{
    return 1;
}
