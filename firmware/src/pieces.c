/* Trajectory pieces in tick time: see pieces.h and docs/fixed-point.md. */
#include "pieces.h"

#include "fixed.h"

void pieces_fd_load(pieces_fd_t *p, const int64_t *diffs, uint8_t degree)
{
    uint8_t i;
    if (degree > PIECES_MAX_DEGREE) {
        degree = PIECES_MAX_DEGREE;
    }
    for (i = 0; i <= PIECES_MAX_DEGREE; i++) {
        p->d[i] = i <= degree ? (uint64_t)diffs[i] : 0u;
    }
    p->degree = degree;
}

#if defined(__AVR__)
#include <string.h>

/* d[i] += d[i+1] for i < n, byte-serial with carry: 60 cycles per difference.
 * avr-gcc would call __adddi3 per difference and save eight call-saved registers. */
static inline void fd_advance(uint64_t *d, uint8_t n)
{
    uint8_t *x = (uint8_t *)d;
    const uint8_t *z = (const uint8_t *)(d + 1);
    uint8_t a, b;
    if (n == 0) {
        return;
    }
    __asm__ __volatile__(
        "1:\n\t"
        "clc\n\t"
        ".rept 8\n\t"
        "ld %[a], X\n\t"
        "ld %[b], Z+\n\t"
        "adc %[a], %[b]\n\t"
        "st X+, %[a]\n\t"
        ".endr\n\t"
        "dec %[n]\n\t"
        "brne 1b\n\t"
        : [x] "+x"(x), [z] "+z"(z), [n] "+r"(n), [a] "=&r"(a), [b] "=&r"(b)
        :
        : "memory");
}

static inline int32_t fd_high_word(const uint64_t *d0)
{
    uint32_t hi; /* the AVR is little-endian: bytes 4..7 are D0 >> 32 */
    memcpy(&hi, (const uint8_t *)d0 + 4, sizeof hi);
    return (int32_t)hi;
}
#else
/* Unsigned additions wrap modulo 2^64: defined, and equal to the reference. */
static inline void fd_advance(uint64_t *d, uint8_t n)
{
    while (n--) {
        d[0] += d[1];
        d++;
    }
}

static inline int32_t fd_high_word(const uint64_t *d0)
{
    return (int32_t)(uint32_t)(*d0 >> 32);
}
#endif

int32_t pieces_fd_step(pieces_fd_t *p)
{
    /* The upper 32 bits of D0: counts in Q8. */
    int32_t out = fd_high_word(&p->d[0]);
    fd_advance(p->d, p->degree);
    return out;
}

int64_t pieces_fd_position(const pieces_fd_t *p)
{
    return (int64_t)p->d[0];
}

void pieces_horner_load(pieces_horner_t *p, const int32_t *b, uint8_t degree, uint8_t shift)
{
    uint8_t i;
    if (degree > PIECES_MAX_DEGREE) {
        degree = PIECES_MAX_DEGREE;
    }
    if (shift < 1) {
        shift = 1;
    } else if (shift > 16) {
        shift = 16;
    }
    for (i = 0; i <= PIECES_MAX_DEGREE; i++) {
        p->b[i] = i <= degree ? b[i] : 0;
    }
    p->degree = degree;
    p->u = 0;
    p->du = (uint16_t)(1u << (16 - shift));
}

int32_t pieces_horner_step(pieces_horner_t *p)
{
    uint8_t i = p->degree;
    uint16_t u = p->u;
    int32_t acc = p->b[i];
    while (i--) {
        acc = fx_add_wrap32(fx_mulhi_s32_u16(acc, u), p->b[i]);
    }
    p->u = (uint16_t)(u + p->du);
    return acc;
}
