/* Sensors and actuators, the I/O part of the board interface (board.h): quadrature
 * encoders and potentiometers in, one signed duty per joint out. Which pin does what
 * comes from the generated armloop_runtime.h (codegen/firmware_build.py, from the
 * model's [joint.pins] and the board file); each port implements the reads and
 * writes (src/avr/: pin-change interrupts, the ADC, the PWM timers; src/native/: plain
 * variables the board program's plant writes).
 *
 * Conventions: a quadrature count rises when A leads B; a potentiometer reads
 * (ADC - 512) counts, scaled by 2^(bits - 10); a positive duty drives toward positive
 * angles, at most ARMLOOP_PWM_TOP in magnitude. */
#ifndef ARMLOOP_RUNTIME_HAL_H
#define ARMLOOP_RUNTIME_HAL_H

#include <stdint.h>

#include "armloop_model.h"
#include "armloop_runtime.h"
#include "board.h"

#if RT_N_QUAD > 0
extern volatile int32_t hal_quad_count[RT_N_QUAD];
#endif
#if RT_N_POT > 0
extern volatile uint16_t hal_pot_raw[RT_N_POT];
#endif
/* Invalid quadrature transitions (both inputs changed between two reads), saturating. */
extern volatile uint8_t hal_encoder_errors;

/* Configure pins, sensor interrupts, the ADC scan and the PWM outputs (duty 0). */
void hal_init(void);
/* Every sensor has a reading (the ADC scan has gone round once). */
uint8_t hal_sensors_ready(void);

/* Read every joint's position (counts) into m[]; interrupts must be off. */
#define HAL_READ_SENSORS(m) RT_READ_SENSORS(m)
/* Write every joint's duty (+-ARMLOOP_PWM_TOP; the port bounds it again). */
#define HAL_WRITE_ACTUATORS(d) board_write_actuators(d)

#endif
