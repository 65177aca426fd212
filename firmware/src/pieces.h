/* Trajectory pieces in tick time, evaluated in integers.
 *
 * Forward differences (the runtime's choice): a piece of degree d carries the
 * exact forward differences D0..Dd of the position (encoder counts, Q40, int64)
 * at its first tick, computed and rounded by the host (codegen/pieces_fixed.py).
 * Each tick: output D0, then D[i] += D[i+1] -- additions only.
 *
 * Horner (kept for comparison and measurement): int32 coefficients in Q8 counts
 * in powers of u = k / 2^s (Q0.16), one 32x16 multiply-high per degree.
 */
#ifndef ARMLOOP_PIECES_H
#define ARMLOOP_PIECES_H

#include <stdint.h>

#define PIECES_MAX_DEGREE 5
#define PIECES_FD_FRAC_BITS 40
#define PIECES_SETPOINT_FRAC_BITS 8

typedef struct {
    uint64_t d[PIECES_MAX_DEGREE + 1]; /* two's complement int64 values */
    uint8_t degree;
} pieces_fd_t;

typedef struct {
    int32_t b[PIECES_MAX_DEGREE + 1]; /* Q8 counts, ascending powers of u */
    uint16_t u;                       /* Q0.16 piece time of the next tick */
    uint16_t du;                      /* 2^(16 - s): u advances by du per tick */
    uint8_t degree;
} pieces_horner_t;

/* Load a forward-difference piece: diffs[0..degree] (int64, Q40 counts). */
void pieces_fd_load(pieces_fd_t *p, const int64_t *diffs, uint8_t degree);

/* Setpoint of this tick, counts Q8 ((int32_t)(D0 >> 32)); then advance one tick. */
int32_t pieces_fd_step(pieces_fd_t *p);

/* pieces_fd_step of p[0..n-1] (consecutive pieces), the setpoints into q_out[0..n-1]. */
void pieces_fd_step_n(pieces_fd_t *p, uint8_t n, int32_t *q_out);

/* Position of this tick without advancing: D0 (counts, Q40). */
int64_t pieces_fd_position(const pieces_fd_t *p);

/* Load a Horner piece: b[0..degree] (Q8 counts), time scale 2^shift ticks, 1 <= shift <= 16. */
void pieces_horner_load(pieces_horner_t *p, const int32_t *b, uint8_t degree, uint8_t shift);

/* Setpoint of this tick, counts Q8; then advance one tick. */
int32_t pieces_horner_step(pieces_horner_t *p);

#endif
