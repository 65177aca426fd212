/* Actuators (and the digital inputs' setup): 8-bit phase-correct PWM at F_CPU/510 = 31.4 kHz (inaudible, within what
 * common H-bridges take) on timers other than Timer1, which is the control timer; a
 * direction pin per joint. The generated RT_PWM_INIT sets the output pins, the
 * compare outputs and starts the timers with every OCR at 0 (no torque until the
 * first tick decides). See hal.h and hal_drive.h. */
#include "hal.h"

volatile uint8_t hal_pwm_sink[2 * ARMLOOP_N_JOINTS];

void hal_encoder_init(void);

static void hal_pwm_init(void)
{
    RT_PWM_INIT();
}

/* The digital inputs (homing switches, the e-stop): inputs, pulled up when active low. */
#define INPUT_INIT(port, bit, active)                                                        \
    DDR##port &= (uint8_t)~(1u << (bit));                                                    \
    if (!(active)) {                                                                         \
        PORT##port |= (uint8_t)(1u << (bit));                                                \
    }

void hal_init(void)
{
    hal_pwm_init();
    hal_encoder_init();
    RT_INPUT_PINS(INPUT_INIT)
}
