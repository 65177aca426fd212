/* Hardware abstraction: sensors (quadrature encoders on pin-change interrupts,
 * potentiometers on the ADC) and actuators (sign-magnitude PWM + direction for an
 * H-bridge). Which pin does what comes from the generated armloop_runtime.h
 * (codegen/firmware_build.py, from the model's [joint.pins] and the board file),
 * as macros, so every register access is a constant address.
 *
 * Conventions: a quadrature count rises when A leads B; a potentiometer reads
 * (ADC - 512) counts, scaled by 2^(bits - 10); positive duty sets the direction pin
 * high and drives toward positive angles; duty magnitude goes to the 8-bit OCR. */
#ifndef ARMLOOP_RUNTIME_HAL_H
#define ARMLOOP_RUNTIME_HAL_H

#include <stdint.h>

#include <avr/io.h>

#include "armloop_model.h"
#include "armloop_runtime.h"

#if ARMLOOP_PWM_TOP > 255
#error "the PWM timers are 8-bit: ARMLOOP_PWM_TOP must be at most 255"
#endif

#if RT_N_QUAD > 0
extern volatile int32_t hal_quad_count[RT_N_QUAD];
#endif
#if RT_N_POT > 0
extern volatile uint16_t hal_pot_raw[RT_N_POT];
#endif
/* Invalid quadrature transitions (both inputs changed between two reads), saturating. */
extern volatile uint8_t hal_encoder_errors;
/* Sink for the outputs of joints that have no PWM pin (benches): same code, same cost. */
extern volatile uint8_t hal_pwm_sink[2 * ARMLOOP_N_JOINTS];

/* Configure pins, pin-change interrupts, the ADC scan and the PWM timers (duty 0). */
void hal_init(void);
/* Every sensor has a reading (the ADC scan has gone round once). */
uint8_t hal_sensors_ready(void);

/* Sign-magnitude output of one joint: direction bit, then |duty| to the OCR, at most
 * ARMLOOP_PWM_TOP. The control step already bounds the duty; the bound here keeps an
 * out-of-range duty from reaching the 8-bit OCR truncated (256 would write 0). With a
 * TOP of 255 the bound tests the duty's high byte: 0 for 0..255, 0xFF for -255..-1
 * (with a low byte other than 0, which is -256). */
#if ARMLOOP_PWM_TOP == 255
#define HAL_DRIVE(duty, OCR, DIRPORT, DIRBIT)                                     \
    do {                                                                          \
        int16_t hal_v_ = (duty);                                                  \
        uint8_t hal_lo_ = (uint8_t)hal_v_;                                        \
        uint8_t hal_hi_ = (uint8_t)((uint16_t)hal_v_ >> 8);                       \
        if (hal_hi_ & 0x80u) {                                                    \
            (DIRPORT) = (uint8_t)((DIRPORT) & (uint8_t)~(1u << (DIRBIT)));        \
            hal_lo_ = (uint8_t)-hal_lo_;                                          \
            if (hal_hi_ != 0xFFu || hal_lo_ == 0u) {                              \
                hal_lo_ = 0xFFu;                                                  \
            }                                                                     \
        } else {                                                                  \
            (DIRPORT) = (uint8_t)((DIRPORT) | (uint8_t)(1u << (DIRBIT)));         \
            if (hal_hi_ != 0u) {                                                  \
                hal_lo_ = 0xFFu;                                                  \
            }                                                                     \
        }                                                                         \
        (OCR) = hal_lo_;                                                          \
    } while (0)
#else
#define HAL_DRIVE(duty, OCR, DIRPORT, DIRBIT)                                     \
    do {                                                                          \
        int16_t hal_v_ = (duty);                                                  \
        if (hal_v_ < 0) {                                                         \
            (DIRPORT) = (uint8_t)((DIRPORT) & (uint8_t)~(1u << (DIRBIT)));        \
            (OCR) = hal_v_ < -ARMLOOP_PWM_TOP ? (uint8_t)ARMLOOP_PWM_TOP          \
                                              : (uint8_t)(-hal_v_);               \
        } else {                                                                  \
            (DIRPORT) = (uint8_t)((DIRPORT) | (uint8_t)(1u << (DIRBIT)));         \
            (OCR) = hal_v_ > ARMLOOP_PWM_TOP ? (uint8_t)ARMLOOP_PWM_TOP           \
                                             : (uint8_t)hal_v_;                   \
        }                                                                         \
    } while (0)
#endif

/* Read every joint's position (counts) into m[]; interrupts must be off. */
#define HAL_READ_SENSORS(m) RT_READ_SENSORS(m)
/* Write every joint's duty (+-ARMLOOP_PWM_TOP; bounded again by HAL_DRIVE). */
#define HAL_WRITE_ACTUATORS(d) RT_WRITE_ACTUATORS(d)

#endif
