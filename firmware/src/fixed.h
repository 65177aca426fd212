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

/* floor(a * u / 2^16) for int32 a and uint16 u, exactly; never overflows.
 *
 * AVR: eight hardware MULs of the bytes of the unsigned view of a, summed at their
 * byte offsets, then a correction for a < 0 (a = a_u - 2^32, so the result loses
 * u << 16). Byte 0 of the product has one term and never carries, so it is not
 * kept. About 50 cycles, against two calls of the 16x16 -> 32 helpers. Elsewhere:
 * the same value from two 16x16 -> 32 products. */
static inline __attribute__((always_inline)) int32_t fx_mulhi_s32_u16(int32_t a, uint16_t u)
{
#if defined(__AVR__)
    int32_t r;
    uint8_t t, z;
    __asm__(
        "clr %[z]\n\t"
        "mul %A[a], %A[u]\n\t"
        "mov %[t], r1\n\t"
        "mul %C[a], %A[u]\n\t"
        "movw %A[r], r0\n\t"
        "mul %D[a], %B[u]\n\t"
        "movw %C[r], r0\n\t"
        "mul %B[a], %A[u]\n\t"
        "add %[t], r0\n\t"
        "adc %A[r], r1\n\t"
        "adc %B[r], %[z]\n\t"
        "adc %C[r], %[z]\n\t"
        "adc %D[r], %[z]\n\t"
        "mul %A[a], %B[u]\n\t"
        "add %[t], r0\n\t"
        "adc %A[r], r1\n\t"
        "adc %B[r], %[z]\n\t"
        "adc %C[r], %[z]\n\t"
        "adc %D[r], %[z]\n\t"
        "mul %B[a], %B[u]\n\t"
        "add %A[r], r0\n\t"
        "adc %B[r], r1\n\t"
        "adc %C[r], %[z]\n\t"
        "adc %D[r], %[z]\n\t"
        "mul %C[a], %B[u]\n\t"
        "add %B[r], r0\n\t"
        "adc %C[r], r1\n\t"
        "adc %D[r], %[z]\n\t"
        "mul %D[a], %A[u]\n\t"
        "add %B[r], r0\n\t"
        "adc %C[r], r1\n\t"
        "adc %D[r], %[z]\n\t"
        "sbrs %D[a], 7\n\t"
        "rjmp 1f\n\t"
        "sub %C[r], %A[u]\n\t"
        "sbc %D[r], %B[u]\n\t"
        "1:\n\t"
        "clr __zero_reg__"
        : [r] "=&r"(r), [t] "=&r"(t), [z] "=&r"(z)
        : [a] "r"(a), [u] "r"(u));
    return r;
#else
    int16_t hi = (int16_t)(a >> 16);
    uint16_t lo = (uint16_t)a;
    return (int32_t)hi * (int32_t)u + (int32_t)(((uint32_t)lo * u) >> 16);
#endif
}

#endif
