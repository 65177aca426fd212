/* (int32_t)(D >> shift) of a forward difference D (int64 held as uint64), for a
 * constant shift 0..40 (the formats' ARMLOOP_QD_SHIFT / ARMLOOP_QDD_SHIFT): bits
 * shift..shift+31, the arithmetic shift then the truncation of the C expression. On
 * the AVR it is read as bytes (avr-gcc would call __ashrdi3): a 4-byte load plus at
 * most 7 single-bit shifts of a 5th byte; past byte 7 the bytes are D's sign. */
#ifndef ARMLOOP_RUNTIME_FD_BITS_H
#define ARMLOOP_RUNTIME_FD_BITS_H

#include <stdint.h>
#include <string.h>

static inline int32_t rt_fd_bits(const uint64_t *d, uint8_t shift)
{
#if defined(__AVR__)
    const uint8_t *b = (const uint8_t *)d + (shift >> 3); /* little-endian */
    uint8_t r = (uint8_t)(shift & 7u);
    uint8_t sign = (uint8_t)((((const uint8_t *)d)[7] & 0x80u) ? 0xFFu : 0u);
    uint32_t lo;
    uint8_t hi;
    if ((shift >> 3) <= 4) {
        memcpy(&lo, b, sizeof lo);
    } else { /* shift 40: bytes 5..7, then the sign */
        lo = (uint32_t)b[0] | (uint32_t)b[1] << 8 | (uint32_t)b[2] << 16 | (uint32_t)sign << 24;
    }
    if (r == 0) {
        return (int32_t)lo;
    }
    /* the 5th byte, or the sign extension past the top */
    hi = (shift >> 3) < 4 ? b[4] : sign;
    return (int32_t)((lo >> r) | ((uint32_t)hi << (32u - r)));
#else
    return (int32_t)(uint32_t)((int64_t)*d >> shift);
#endif
}

#define RT_FD_BITS(d, shift) rt_fd_bits((d), (uint8_t)(shift))

/* D < 0 (as int64), D == 0, and D = q << 32 (a setpoint q, counts Q8, as a Q40 D0): by
 * bytes on the AVR, where avr-gcc would call __lshrdi3, __cmpdi2 and __ashldi3. */
static inline uint8_t rt_fd_negative(const uint64_t *d)
{
#if defined(__AVR__)
    return (uint8_t)(((const uint8_t *)d)[7] >> 7);
#else
    return (uint8_t)((int64_t)*d < 0);
#endif
}

static inline uint8_t rt_fd_zero(const uint64_t *d)
{
#if defined(__AVR__)
    uint32_t lo, hi;
    memcpy(&lo, d, sizeof lo);
    memcpy(&hi, (const uint8_t *)d + 4, sizeof hi);
    return (uint8_t)((lo | hi) == 0u);
#else
    return (uint8_t)(*d == 0u);
#endif
}

static inline void rt_fd_set_q8(uint64_t *d, int32_t q)
{
#if defined(__AVR__)
    uint32_t zero = 0u;
    memcpy(d, &zero, sizeof zero);
    memcpy((uint8_t *)d + 4, &q, sizeof q);
#else
    *d = (uint64_t)(uint32_t)q << 32;
#endif
}

#endif
