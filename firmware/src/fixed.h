/* Fixed-point helpers with defined C semantics.
 *
 * Signed overflow is undefined in C, so every operation that may wrap is done in
 * the unsigned type of the same width and converted back (gcc defines that
 * conversion modulo 2^N). Right shifts of negative values are arithmetic (gcc).
 * The integer reference of each helper is in codegen/fixed.py.
 */
#ifndef ARMLOOP_FIXED_H
#define ARMLOOP_FIXED_H

#include <stdint.h>

#if defined(__AVR__)
/* An empty asm that pins two 16-bit halves in registers: without it avr-gcc folds
 * the halves back into 32-bit operands and calls __mulsi3 instead of its fast
 * 16x16 -> 32 helpers. No code is emitted. */
#define FX_PIN_HALVES(hi, lo) __asm__("" : "+r"(hi), "+r"(lo))
#else
#define FX_PIN_HALVES(hi, lo) ((void)0)
#endif

static inline int16_t fx_add_wrap16(int16_t a, int16_t b)
{
    return (int16_t)(uint16_t)((uint16_t)a + (uint16_t)b);
}

static inline int32_t fx_add_wrap32(int32_t a, int32_t b)
{
    return (int32_t)((uint32_t)a + (uint32_t)b);
}

static inline int32_t fx_sub_wrap32(int32_t a, int32_t b)
{
    return (int32_t)((uint32_t)a - (uint32_t)b);
}

static inline int64_t fx_add_wrap64(int64_t a, int64_t b)
{
    return (int64_t)((uint64_t)a + (uint64_t)b);
}

static inline int32_t fx_shl_wrap32(int32_t x, uint8_t n)
{
    return (int32_t)((uint32_t)x << n);
}

static inline int16_t fx_sat16(int32_t x)
{
    return x > INT16_MAX ? INT16_MAX : x < INT16_MIN ? INT16_MIN : (int16_t)x;
}

static inline int32_t fx_sat32(int64_t x)
{
    return x > INT32_MAX ? INT32_MAX : x < INT32_MIN ? INT32_MIN : (int32_t)x;
}

static inline int32_t fx_add_sat32(int32_t a, int32_t b)
{
    return fx_sat32((int64_t)a + b);
}

/* Round half up: (x + 2^(n-1)) >> n with the add wrapping; 1 <= n <= 31. */
static inline int32_t fx_rshr32(int32_t x, uint8_t n)
{
    return fx_add_wrap32(x, (int32_t)((uint32_t)1 << (n - 1))) >> n;
}

/* int16 x int16 -> int32 (one hardware-assisted widening multiply on the AVR). */
static inline int32_t fx_mul16x16(int16_t a, int16_t b)
{
    return (int32_t)a * (int32_t)b;
}

/* floor(a * u / 2^16) for int32 a and uint16 u, exactly, from two 16x16 -> 32
 * products: a = hi * 2^16 + lo with hi signed, lo unsigned. Never overflows. */
static inline int32_t fx_mulhi_s32_u16(int32_t a, uint16_t u)
{
    int16_t hi = (int16_t)(a >> 16);
    uint16_t lo = (uint16_t)a;
    FX_PIN_HALVES(hi, lo);
    return (int32_t)hi * (int32_t)u + (int32_t)(((uint32_t)lo * u) >> 16);
}

#endif
