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

int32_t pieces_fd_step(pieces_fd_t *p)
{
    /* The upper 32 bits of D0: counts in Q8, a byte move on the AVR. */
    int32_t out = (int32_t)(uint32_t)(p->d[0] >> 32);
    uint64_t *d = p->d;
    uint8_t n = p->degree;
    /* Unsigned additions wrap modulo 2^64: defined, and equal to the reference. */
    while (n--) {
        d[0] += d[1];
        d++;
    }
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
