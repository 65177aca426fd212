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
#include <stddef.h>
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
        "breq .+2\n\t"
        "rjmp 1b\n\t"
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

#if defined(__AVR__)
/* Every piece of p[0..n-1] one tick: q_out[j] = (int32_t)(D0 >> 32), then D[i] += D[i+1]
 * for i < degree. Byte-serial with carry, and chained: the old D[i+1] loaded to be
 * added into D[i] stays in registers as the next sum's left operand, so each byte of
 * each difference is loaded once and stored once (40 cycles per difference; 60 with a
 * load of both operands). Registers r2..r9 are saved once per call, not per joint. */
_Static_assert(offsetof(pieces_fd_t, degree) == 48 && sizeof(pieces_fd_t) <= 63,
               "the displacements and the stride of pieces_fd_step_n");

void pieces_fd_step_n(pieces_fd_t *p, uint8_t n, int32_t *q_out)
{
    if (n == 0) {
        return;
    }
    __asm__ __volatile__(
        "1:\n\t"
        "ldd r0, Z+48\n\t"
        "ldd r18, Z+0\n\t"
        "ldd r19, Z+1\n\t"
        "ldd r20, Z+2\n\t"
        "ldd r21, Z+3\n\t"
        "ldd r22, Z+4\n\t"
        "ldd r23, Z+5\n\t"
        "ldd r24, Z+6\n\t"
        "ldd r25, Z+7\n\t"
        "st X+, r22\n\t"
        "st X+, r23\n\t"
        "st X+, r24\n\t"
        "st X+, r25\n\t"
        "tst r0\n\t"
        "brne .+2\n\t"
        "rjmp 2f\n\t"
        "ldd r2, Z+8\n\t"
        "add r18, r2\n\t"
        "std Z+0, r18\n\t"
        "ldd r3, Z+9\n\t"
        "adc r19, r3\n\t"
        "std Z+1, r19\n\t"
        "ldd r4, Z+10\n\t"
        "adc r20, r4\n\t"
        "std Z+2, r20\n\t"
        "ldd r5, Z+11\n\t"
        "adc r21, r5\n\t"
        "std Z+3, r21\n\t"
        "ldd r6, Z+12\n\t"
        "adc r22, r6\n\t"
        "std Z+4, r22\n\t"
        "ldd r7, Z+13\n\t"
        "adc r23, r7\n\t"
        "std Z+5, r23\n\t"
        "ldd r8, Z+14\n\t"
        "adc r24, r8\n\t"
        "std Z+6, r24\n\t"
        "ldd r9, Z+15\n\t"
        "adc r25, r9\n\t"
        "std Z+7, r25\n\t"
        "dec r0\n\t"
        "brne .+2\n\t"
        "rjmp 2f\n\t"
        "ldd r18, Z+16\n\t"
        "add r2, r18\n\t"
        "std Z+8, r2\n\t"
        "ldd r19, Z+17\n\t"
        "adc r3, r19\n\t"
        "std Z+9, r3\n\t"
        "ldd r20, Z+18\n\t"
        "adc r4, r20\n\t"
        "std Z+10, r4\n\t"
        "ldd r21, Z+19\n\t"
        "adc r5, r21\n\t"
        "std Z+11, r5\n\t"
        "ldd r22, Z+20\n\t"
        "adc r6, r22\n\t"
        "std Z+12, r6\n\t"
        "ldd r23, Z+21\n\t"
        "adc r7, r23\n\t"
        "std Z+13, r7\n\t"
        "ldd r24, Z+22\n\t"
        "adc r8, r24\n\t"
        "std Z+14, r8\n\t"
        "ldd r25, Z+23\n\t"
        "adc r9, r25\n\t"
        "std Z+15, r9\n\t"
        "dec r0\n\t"
        "brne .+2\n\t"
        "rjmp 2f\n\t"
        "ldd r2, Z+24\n\t"
        "add r18, r2\n\t"
        "std Z+16, r18\n\t"
        "ldd r3, Z+25\n\t"
        "adc r19, r3\n\t"
        "std Z+17, r19\n\t"
        "ldd r4, Z+26\n\t"
        "adc r20, r4\n\t"
        "std Z+18, r20\n\t"
        "ldd r5, Z+27\n\t"
        "adc r21, r5\n\t"
        "std Z+19, r21\n\t"
        "ldd r6, Z+28\n\t"
        "adc r22, r6\n\t"
        "std Z+20, r22\n\t"
        "ldd r7, Z+29\n\t"
        "adc r23, r7\n\t"
        "std Z+21, r23\n\t"
        "ldd r8, Z+30\n\t"
        "adc r24, r8\n\t"
        "std Z+22, r24\n\t"
        "ldd r9, Z+31\n\t"
        "adc r25, r9\n\t"
        "std Z+23, r25\n\t"
        "dec r0\n\t"
        "brne .+2\n\t"
        "rjmp 2f\n\t"
        "ldd r18, Z+32\n\t"
        "add r2, r18\n\t"
        "std Z+24, r2\n\t"
        "ldd r19, Z+33\n\t"
        "adc r3, r19\n\t"
        "std Z+25, r3\n\t"
        "ldd r20, Z+34\n\t"
        "adc r4, r20\n\t"
        "std Z+26, r4\n\t"
        "ldd r21, Z+35\n\t"
        "adc r5, r21\n\t"
        "std Z+27, r5\n\t"
        "ldd r22, Z+36\n\t"
        "adc r6, r22\n\t"
        "std Z+28, r6\n\t"
        "ldd r23, Z+37\n\t"
        "adc r7, r23\n\t"
        "std Z+29, r7\n\t"
        "ldd r24, Z+38\n\t"
        "adc r8, r24\n\t"
        "std Z+30, r8\n\t"
        "ldd r25, Z+39\n\t"
        "adc r9, r25\n\t"
        "std Z+31, r9\n\t"
        "dec r0\n\t"
        "brne .+2\n\t"
        "rjmp 2f\n\t"
        "ldd r2, Z+40\n\t"
        "add r18, r2\n\t"
        "std Z+32, r18\n\t"
        "ldd r3, Z+41\n\t"
        "adc r19, r3\n\t"
        "std Z+33, r19\n\t"
        "ldd r4, Z+42\n\t"
        "adc r20, r4\n\t"
        "std Z+34, r20\n\t"
        "ldd r5, Z+43\n\t"
        "adc r21, r5\n\t"
        "std Z+35, r21\n\t"
        "ldd r6, Z+44\n\t"
        "adc r22, r6\n\t"
        "std Z+36, r22\n\t"
        "ldd r7, Z+45\n\t"
        "adc r23, r7\n\t"
        "std Z+37, r23\n\t"
        "ldd r8, Z+46\n\t"
        "adc r24, r8\n\t"
        "std Z+38, r24\n\t"
        "ldd r9, Z+47\n\t"
        "adc r25, r9\n\t"
        "std Z+39, r25\n\t"
        "2:\n\t"
        "adiw r30, %[stride]\n\t"
        "dec %[n]\n\t"
        "breq .+2\n\t"
        "rjmp 1b\n\t"
        : "+z"(p), "+x"(q_out), [n] "+r"(n)
        : [stride] "I"(sizeof(pieces_fd_t))
        : "r18", "r19", "r20", "r21", "r22", "r23", "r24", "r25", "r2", "r3", "r4", "r5", "r6", "r7", "r8", "r9", "memory");
}
#else
void pieces_fd_step_n(pieces_fd_t *p, uint8_t n, int32_t *q_out)
{
    uint8_t j;
    for (j = 0; j < n; j++) {
        q_out[j] = pieces_fd_step(&p[j]);
    }
}
#endif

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
