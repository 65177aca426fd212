/* HAL_DRIVE: the sign-magnitude output of one joint for an H-bridge, on the AVR's
 * 8-bit PWM timers: direction bit, then |duty| to the OCR, at most ARMLOOP_PWM_TOP.
 * Positive duty sets the direction pin high and drives toward positive angles. The
 * control step already bounds the duty; the bound here keeps an out-of-range duty from
 * reaching the 8-bit OCR truncated (256 would write 0). With a TOP of 255 the bound
 * tests the duty's high byte: 0 for 0..255, 0xFF for -255..-1 (with a low byte other
 * than 0, which is -256). Only plain C: a host test runs it on every int16 duty. */
#ifndef ARMLOOP_AVR_HAL_DRIVE_H
#define ARMLOOP_AVR_HAL_DRIVE_H

#include <stdint.h>

#include "armloop_model.h"

#if ARMLOOP_PWM_TOP > 255
#error "the PWM timers are 8-bit: ARMLOOP_PWM_TOP must be at most 255"
#endif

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

#endif
