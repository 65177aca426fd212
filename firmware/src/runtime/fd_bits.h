/* (int32_t)(D >> shift) of a forward difference D (int64 held as uint64), for a
 * constant shift 0..40 (the formats' ARMLOOP_QD_SHIFT / ARMLOOP_QDD_SHIFT): bits
 * shift..shift+31, the arithmetic shift then the truncation of the C expression. On
 * the AVR it is read as bytes (avr-gcc would call __ashrdi3): a 4-byte load plus at
 * most 7 single-bit shifts of a 5th byte.
 *
 * Widths: D1..D5 count only in their low w bytes (RT_FD_BYTES_k, see fd_step.h): the
 * *_w readers take D as the signed w-byte number there, the bytes from w up being its
 * sign whatever memory holds. A constant w folds into the byte moves; w = 8 is the
 * whole int64. Elsewhere than on the AVR the readers take all 8 bytes (the pass there
 * keeps them, and within the widths they are the same number). */
#ifndef ARMLOOP_RUNTIME_FD_BITS_H
#define ARMLOOP_RUNTIME_FD_BITS_H

#include <stdint.h>
#include <string.h>

#if defined(__AVR__)
/* Byte i of D as a w-byte signed number: past its top, the sign. */
static inline uint8_t rt_fd_byte(const uint8_t *d, uint8_t i, uint8_t w, uint8_t sign)
{
    return i < w ? d[i] : sign;
}
#endif

static inline int32_t rt_fd_bits_w(const uint64_t *d, uint8_t shift, uint8_t w)
{
#if defined(__AVR__)
    const uint8_t *b = (const uint8_t *)d;
    uint8_t s0 = (uint8_t)(shift >> 3); /* little-endian */
    uint8_t r = (uint8_t)(shift & 7u);
    uint8_t sign = (uint8_t)((b[w - 1u] & 0x80u) ? 0xFFu : 0u);
    uint32_t lo;
    if (s0 + 4u <= w) {
        memcpy(&lo, b + s0, sizeof lo);
    } else {
        lo = (uint32_t)rt_fd_byte(b, s0, w, sign) |
             (uint32_t)rt_fd_byte(b, (uint8_t)(s0 + 1u), w, sign) << 8 |
             (uint32_t)rt_fd_byte(b, (uint8_t)(s0 + 2u), w, sign) << 16 |
             (uint32_t)rt_fd_byte(b, (uint8_t)(s0 + 3u), w, sign) << 24;
    }
    if (r == 0) {
        return (int32_t)lo;
    }
    /* the 5th byte, or the sign past the top */
    return (int32_t)((lo >> r) |
                     ((uint32_t)rt_fd_byte(b, (uint8_t)(s0 + 4u), w, sign) << (32u - r)));
#else
    (void)w;
    return (int32_t)(uint32_t)((int64_t)*d >> shift);
#endif
}

static inline int32_t rt_fd_bits(const uint64_t *d, uint8_t shift)
{
    return rt_fd_bits_w(d, shift, 8u);
}

#define RT_FD_BITS(d, shift) rt_fd_bits((d), (uint8_t)(shift))
#define RT_FD_BITS_W(d, shift, w) rt_fd_bits_w((d), (uint8_t)(shift), (uint8_t)(w))

/* D < 0 (as int64), D == 0, and D = q << 32 (a setpoint q, counts Q8, as a Q40 D0): by
 * bytes on the AVR, where avr-gcc would call __lshrdi3, __cmpdi2 and __ashldi3. The *_w
 * forms read D as a w-byte number. */
static inline uint8_t rt_fd_negative_w(const uint64_t *d, uint8_t w)
{
#if defined(__AVR__)
    return (uint8_t)(((const uint8_t *)d)[w - 1u] >> 7);
#else
    (void)w;
    return (uint8_t)((int64_t)*d < 0);
#endif
}

static inline uint8_t rt_fd_zero_w(const uint64_t *d, uint8_t w)
{
#if defined(__AVR__)
    const uint8_t *b = (const uint8_t *)d;
    uint32_t lo;
    uint8_t hi = 0u, i;
    if (w < 4u) {
        lo = 0u;
        for (i = 0; i < w; i++) {
            hi = (uint8_t)(hi | b[i]);
        }
    } else {
        memcpy(&lo, b, sizeof lo);
        for (i = 4u; i < w; i++) {
            hi = (uint8_t)(hi | b[i]);
        }
    }
    return (uint8_t)((lo | hi) == 0u);
#else
    (void)w;
    return (uint8_t)(*d == 0u);
#endif
}

static inline uint8_t rt_fd_negative(const uint64_t *d)
{
    return rt_fd_negative_w(d, 8u);
}

static inline uint8_t rt_fd_zero(const uint64_t *d)
{
    return rt_fd_zero_w(d, 8u);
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
