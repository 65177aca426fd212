/* One tick of the running slot's pieces into the control step's desired motion:
 *
 *   in->qd_des[j]  = (int32_t)(D1 >> ARMLOOP_QD_SHIFT)
 *   in->qdd_des[j] = (int32_t)(D2 >> ARMLOOP_QDD_SHIFT)
 *   in->q_des[j]   = (int32_t)(D0 >> 32)            (all of the piece before the step)
 *   then D[i] += D[i+1] for i < degree              (pieces_fd_step of every joint)
 *
 * On the AVR, when both shifts are whole bytes (the formats choose multiples of 8) of at
 * most 32, one chained add-with-carry pass does it all (pieces_fd_step_n's pass, see
 * pieces.c): the old D1 and D2 are in registers for their sums anyway, so qd and qdd are
 * four stores each instead of a second pass over the pieces. A piece of degree 5 (the
 * worst case) runs straight through, other degrees test the count after each sum; a
 * piece of degree 0 or 1 reads its (unused) D1/D2 from memory, as the C expression does. Elsewhere, or for
 * other shifts: rt_fd_bits per joint, then pieces_fd_step_n.
 *
 * The pass walks the outputs with Y: inline it only into a function that needs no frame
 * pointer (rt_tick has none; avr-gcc otherwise stops with "can't find a register in
 * class POINTER_Y_REGS"). */
#ifndef ARMLOOP_RUNTIME_FD_STEP_H
#define ARMLOOP_RUNTIME_FD_STEP_H

#include <stddef.h>
#include <stdint.h>

#include "armloop_model.h"
#include "fd_bits.h"
#include "pieces.h"

#if defined(__AVR__) && ARMLOOP_QD_SHIFT % 8 == 0 && ARMLOOP_QD_SHIFT <= 32 && \
    ARMLOOP_QDD_SHIFT % 8 == 0 && ARMLOOP_QDD_SHIFT <= 32
#define RT_FD_STEP_ASM 1
#endif

#ifdef RT_FD_STEP_ASM
/* Y walks q_des (st Y+); qd_des and qdd_des are reached by displacement from it. */
#define RT_FD_QD_DISP (offsetof(armloop_inputs_t, qd_des) - offsetof(armloop_inputs_t, q_des) - 4)
#define RT_FD_QDD_DISP (offsetof(armloop_inputs_t, qdd_des) - offsetof(armloop_inputs_t, q_des) - 4)
_Static_assert(offsetof(pieces_fd_t, degree) == 48 && sizeof(pieces_fd_t) <= 63,
               "the displacements and the stride of rt_fd_step");
_Static_assert(RT_FD_QDD_DISP + 3 <= 63 && RT_FD_QD_DISP + 3 <= 63,
               "qd_des/qdd_des within a displacement of q_des (at most 8 joints)");

/* One byte of D[i] += D[i+1] (byte b): the old D[i+1] byte loaded into s, added into the
 * old D[i] byte in a (which holds it from the previous sum), stored back. */
#define RT_FD_ADD(op, a, s, i, b) \
    "ldd " s ", Z+" #i "*8+8+" #b "\n\t" op " " a ", " s "\n\t" "std Z+" #i "*8+" #b ", " a "\n\t"
/* D[i] += D[i+1] with the old D[i] in registers A (r18..r25) and D[i+1] loaded into B
 * (r2..r9), or the other way round (_BA). */
#define RT_FD_SUM_AB(i)                                                                   \
    RT_FD_ADD("add", "r18", "r2", i, 0) RT_FD_ADD("adc", "r19", "r3", i, 1)              \
    RT_FD_ADD("adc", "r20", "r4", i, 2) RT_FD_ADD("adc", "r21", "r5", i, 3)              \
    RT_FD_ADD("adc", "r22", "r6", i, 4) RT_FD_ADD("adc", "r23", "r7", i, 5)              \
    RT_FD_ADD("adc", "r24", "r8", i, 6) RT_FD_ADD("adc", "r25", "r9", i, 7)
#define RT_FD_SUM_BA(i)                                                                   \
    RT_FD_ADD("add", "r2", "r18", i, 0) RT_FD_ADD("adc", "r3", "r19", i, 1)              \
    RT_FD_ADD("adc", "r4", "r20", i, 2) RT_FD_ADD("adc", "r5", "r21", i, 3)              \
    RT_FD_ADD("adc", "r6", "r22", i, 4) RT_FD_ADD("adc", "r7", "r23", i, 5)              \
    RT_FD_ADD("adc", "r8", "r24", i, 6) RT_FD_ADD("adc", "r9", "r25", i, 7)

/* qd from the old D1 in B, qdd from the old D2 in A (Y is past q_des[j] by then). */
#define RT_FD_STORE_QD                                                                    \
    "std Y+%[qdo]+0, r%[b0]\n\t" "std Y+%[qdo]+1, r%[b1]\n\t"                            \
    "std Y+%[qdo]+2, r%[b2]\n\t" "std Y+%[qdo]+3, r%[b3]\n\t"
#define RT_FD_STORE_QDD                                                                   \
    "std Y+%[qddo]+0, r%[a0]\n\t" "std Y+%[qddo]+1, r%[a1]\n\t"                          \
    "std Y+%[qddo]+2, r%[a2]\n\t" "std Y+%[qddo]+3, r%[a3]\n\t"

static inline void rt_fd_step(pieces_fd_t *p, armloop_inputs_t *in)
{
    int32_t *y = in->q_des;
    uint8_t n = ARMLOOP_N_JOINTS;
    __asm__ __volatile__(
        "rjmp 1f\n\t"
        /* degree 0: qd from D1 in memory, then as degree 1 */
        "8:\n\t"
        "ldd r0, Z+8+%[qdb]+0\n\t" "std Y+%[qdo]+0, r0\n\t"
        "ldd r0, Z+8+%[qdb]+1\n\t" "std Y+%[qdo]+1, r0\n\t"
        "ldd r0, Z+8+%[qdb]+2\n\t" "std Y+%[qdo]+2, r0\n\t"
        "ldd r0, Z+8+%[qdb]+3\n\t" "std Y+%[qdo]+3, r0\n\t"
        /* degree 1: qdd from D2 in memory */
        "9:\n\t"
        "ldd r0, Z+16+%[qddb]+0\n\t" "std Y+%[qddo]+0, r0\n\t"
        "ldd r0, Z+16+%[qddb]+1\n\t" "std Y+%[qddo]+1, r0\n\t"
        "ldd r0, Z+16+%[qddb]+2\n\t" "std Y+%[qddo]+2, r0\n\t"
        "ldd r0, Z+16+%[qddb]+3\n\t" "std Y+%[qddo]+3, r0\n\t"
        "rjmp 7f\n\t"
        /* degree other than 5: the sums up to the degree (more than 5: all five) */
        "3:\n\t"
        "tst r26\n\t"
        "breq 8b\n\t"
        RT_FD_SUM_AB(0) RT_FD_STORE_QD
        "dec r26\n\t"
        "breq 9b\n\t"
        RT_FD_SUM_BA(1) RT_FD_STORE_QDD
        "dec r26\n\t"
        "brne .+2\n\t"
        "rjmp 7f\n\t"
        RT_FD_SUM_AB(2)
        "dec r26\n\t"
        "brne .+2\n\t"
        "rjmp 7f\n\t"
        RT_FD_SUM_BA(3)
        "dec r26\n\t"
        "brne .+2\n\t"
        "rjmp 7f\n\t"
        RT_FD_SUM_AB(4)
        "rjmp 7f\n\t"
        /* per joint: degree, D0; q = bytes 4..7 of D0 */
        "1:\n\t"
        "ldd r26, Z+48\n\t"
        "ldd r18, Z+0\n\t" "ldd r19, Z+1\n\t" "ldd r20, Z+2\n\t" "ldd r21, Z+3\n\t"
        "ldd r22, Z+4\n\t" "ldd r23, Z+5\n\t" "ldd r24, Z+6\n\t" "ldd r25, Z+7\n\t"
        "st Y+, r22\n\t" "st Y+, r23\n\t" "st Y+, r24\n\t" "st Y+, r25\n\t"
        "cpi r26, 5\n\t"
        "breq .+2\n\t"
        "rjmp 3b\n\t"
        /* degree 5 (the worst case) straight through */
        RT_FD_SUM_AB(0) RT_FD_STORE_QD /* D0 += D1: the old D1 stays in B */
        RT_FD_SUM_BA(1) RT_FD_STORE_QDD /* D1 += D2: the old D2 stays in A */
        RT_FD_SUM_AB(2) RT_FD_SUM_BA(3) RT_FD_SUM_AB(4)
        "7:\n\t"
        "adiw r30, %[stride]\n\t"
        "dec %[n]\n\t"
        "breq .+2\n\t"
        "rjmp 1b\n\t"
        : "+z"(p), "+y"(y), [n] "+r"(n)
        : [stride] "I"(sizeof(pieces_fd_t)), [qdo] "I"(RT_FD_QD_DISP),
          [qddo] "I"(RT_FD_QDD_DISP), [qdb] "I"(ARMLOOP_QD_SHIFT / 8),
          [qddb] "I"(ARMLOOP_QDD_SHIFT / 8), [b0] "n"(2 + ARMLOOP_QD_SHIFT / 8),
          [b1] "n"(3 + ARMLOOP_QD_SHIFT / 8), [b2] "n"(4 + ARMLOOP_QD_SHIFT / 8),
          [b3] "n"(5 + ARMLOOP_QD_SHIFT / 8), [a0] "n"(18 + ARMLOOP_QDD_SHIFT / 8),
          [a1] "n"(19 + ARMLOOP_QDD_SHIFT / 8), [a2] "n"(20 + ARMLOOP_QDD_SHIFT / 8),
          [a3] "n"(21 + ARMLOOP_QDD_SHIFT / 8)
        : "r18", "r19", "r20", "r21", "r22", "r23", "r24", "r25", "r26", "r2", "r3", "r4",
          "r5", "r6", "r7", "r8", "r9", "memory");
}
#else
static inline void rt_fd_step(pieces_fd_t *p, armloop_inputs_t *in)
{
    uint8_t j;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
        in->qd_des[j] = RT_FD_BITS(&p[j].d[1], ARMLOOP_QD_SHIFT);
        in->qdd_des[j] = RT_FD_BITS(&p[j].d[2], ARMLOOP_QDD_SHIFT);
    }
    pieces_fd_step_n(p, ARMLOOP_N_JOINTS, in->q_des);
}
#endif

#endif
