/* One tick of the running slot's pieces into the control step's desired motion:
 *
 *   in->qd_des[j]  = (int32_t)(D1 >> ARMLOOP_QD_SHIFT)
 *   in->qdd_des[j] = (int32_t)(D2 >> ARMLOOP_QDD_SHIFT)
 *   in->q_des[j]   = (int32_t)(D0 >> 32)            (all of the piece before the step)
 *   then D[i] += D[i+1] for i < degree              (pieces_fd_step of every joint)
 *
 * Widths: D0 is the whole int64, but each Dk (k >= 1) is a signed number in the low
 * RT_FD_BYTES_k = W_k bytes of its slot (armloop_runtime.h, from the model's v_max and
 * a_max: codegen/pieces_fixed.py fd_widths; W_1 >= W_2 >= .. >= W_5). The host sends
 * only pieces whose differences stay within them at every tick and the link layer
 * refuses others at load, so the sums of the low bytes are the sums of the int64s, and
 * the bytes above need no work: on the AVR the pass adds the W_k+1 bytes of Dk+1 into Dk
 * (the sign of Dk+1 into Dk's bytes from W_k+1 to W_k) and never reads nor writes Dk's
 * bytes from W_k up. Every reader of D1..D5 therefore takes only the low W_k bytes
 * (rt_fd_bits_w, rt_fd_zero_w, rt_fd_negative_w of fd_bits.h).
 *
 * On the AVR, when both shifts are whole bytes (the formats choose multiples of 8) of at
 * most 32, one chained add-with-carry pass does it all: the old D1 and D2 are in
 * registers for their sums anyway, so qd and qdd are four stores each instead of a
 * second pass over the pieces. A piece of degree 5 (the worst case) runs straight
 * through, other degrees test the count after each sum; a piece of degree 0 or 1 reads
 * its (unused) D1/D2 from memory, as the C expression does. Elsewhere, or for other
 * shifts: the readers per joint, then pieces_fd_step_n (pieces.c), which adds all 8
 * bytes: within the widths the same numbers (the bytes above stay the sign there).
 *
 * The pass walks the outputs with Y: inline it only into a function that needs no frame
 * pointer (rt_tick has none; avr-gcc otherwise stops with "can't find a register in
 * class POINTER_Y_REGS"). */
#ifndef ARMLOOP_RUNTIME_FD_STEP_H
#define ARMLOOP_RUNTIME_FD_STEP_H

#include <stddef.h>
#include <stdint.h>

#include "armloop_model.h"
#include "armloop_runtime.h"
#include "fd_bits.h"
#include "pieces.h"

_Static_assert(RT_FD_BYTES_1 <= 8 && RT_FD_BYTES_5 >= 1 && RT_FD_BYTES_1 >= RT_FD_BYTES_2 &&
                   RT_FD_BYTES_2 >= RT_FD_BYTES_3 && RT_FD_BYTES_3 >= RT_FD_BYTES_4 &&
                   RT_FD_BYTES_4 >= RT_FD_BYTES_5,
               "the widths of D1..D5: 1..8 bytes, never growing with the order");

/* The readers of D1 and D2 (the stop pieces', the qd/qdd of other shifts). */
#define RT_FD_D1_BITS(p, shift) RT_FD_BITS_W(&(p)->d[1], (shift), RT_FD_BYTES_1)
#define RT_FD_D2_BITS(p, shift) RT_FD_BITS_W(&(p)->d[2], (shift), RT_FD_BYTES_2)
#define RT_FD_D1_ZERO(p) rt_fd_zero_w(&(p)->d[1], RT_FD_BYTES_1)
#define RT_FD_D1_NEGATIVE(p) rt_fd_negative_w(&(p)->d[1], RT_FD_BYTES_1)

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

/* D1 needs its sign in r27 where the sum into D0 or qd reads bytes of it past W_1, D2
 * where the sum into D1 or qdd reads past W_2, D3..D5 where they are narrower than the
 * difference they are added into. */
#define RT_FD_SG0 (RT_FD_BYTES_1 < 8 || ARMLOOP_QD_SHIFT / 8 + 3 >= RT_FD_BYTES_1)
#define RT_FD_SG1 (RT_FD_BYTES_2 < RT_FD_BYTES_1 || ARMLOOP_QDD_SHIFT / 8 + 3 >= RT_FD_BYTES_2)

/* The pass's assembler macros (defined and purged in each copy of the asm):
 *   rt_fd_sign r: r27 = 0x00 or 0xFF, the sign of register r; the carry is kept.
 *   rt_fd_sum i, wd, ws, a, s, sg: D[i] += D[i+1], byte-serial with carry, for the wd
 *     bytes of D[i] (old value in registers a, a+1, ..: the previous sum loaded it) and
 *     the ws <= wd bytes of D[i+1], loaded into s, s+1, .. (the next sum's a); the bytes
 *     of D[i] past ws get the sign of D[i+1] (r27, computed when sg). Bytes of D[i] from
 *     wd up and of D[i+1] from ws up are neither read nor written.
 *   rt_fd_store o, first, w, r: bytes first..first+3 of a w-byte difference held in
 *     registers r, r+1, .. to Y+o..Y+o+3 (past w: r27, its sign).
 *   rt_fd_copy o, off, first, w: the same from the w-byte difference at Z+off (its sign
 *     through r0 into r27). */
#define RT_FD_MACROS                                                                      \
    ".macro rt_fd_sign r\n\t"                                                             \
    "clr r27\n\t" "sbrc \\r, 7\n\t" "dec r27\n\t"                                         \
    ".endm\n\t"                                                                           \
    ".macro rt_fd_sum i, wd, ws, a, s, sg\n\t"                                            \
    ".irp b, 0,1,2,3,4,5,6,7\n\t"                                                         \
    ".if \\b < \\wd\n\t"                                                                  \
    ".if \\b < \\ws\n\t"                                                                  \
    "ldd \\s+\\b, Z+\\i*8+8+\\b\n\t"                                                      \
    ".if (\\b == \\ws - 1) && \\sg\n\t" "rt_fd_sign \\s+\\b\n\t" ".endif\n\t"             \
    ".if \\b == 0\n\t" "add \\a+\\b, \\s+\\b\n\t" ".else\n\t" "adc \\a+\\b, \\s+\\b\n\t"   \
    ".endif\n\t"                                                                          \
    ".else\n\t"                                                                           \
    "adc \\a+\\b, r27\n\t"                                                                \
    ".endif\n\t"                                                                          \
    "std Z+\\i*8+\\b, \\a+\\b\n\t"                                                        \
    ".endif\n\t"                                                                          \
    ".endr\n\t"                                                                           \
    ".endm\n\t"                                                                           \
    ".macro rt_fd_store o, first, w, r\n\t"                                               \
    ".irp k, 0,1,2,3\n\t"                                                                 \
    ".if \\first + \\k < \\w\n\t" "std Y+\\o+\\k, \\r+\\first+\\k\n\t"                    \
    ".else\n\t" "std Y+\\o+\\k, r27\n\t" ".endif\n\t"                                     \
    ".endr\n\t"                                                                           \
    ".endm\n\t"                                                                           \
    ".macro rt_fd_copy o, off, first, w\n\t"                                              \
    ".if \\first + 3 >= \\w\n\t" "ldd r0, Z+\\off+\\w-1\n\t" "rt_fd_sign 0\n\t" ".endif\n\t" \
    ".irp k, 0,1,2,3\n\t"                                                                 \
    ".if \\first + \\k < \\w\n\t" "ldd r0, Z+\\off+\\first+\\k\n\t" "std Y+\\o+\\k, r0\n\t" \
    ".else\n\t" "std Y+\\o+\\k, r27\n\t" ".endif\n\t"                                     \
    ".endr\n\t"                                                                           \
    ".endm\n\t"
#define RT_FD_PURGE ".purgem rt_fd_sign\n\t" ".purgem rt_fd_sum\n\t" ".purgem rt_fd_store\n\t" \
    ".purgem rt_fd_copy\n\t"

/* Register A is r18..r25 (18), B r2..r9 (2): the sums alternate which holds the old D[i].
 * B holds D1, D3 and D5: W_1 registers (call-saved, so only those are clobbered). */
#if RT_FD_BYTES_1 == 8
#define RT_FD_CLOBBER_B "r2", "r3", "r4", "r5", "r6", "r7", "r8", "r9",
#elif RT_FD_BYTES_1 == 7
#define RT_FD_CLOBBER_B "r2", "r3", "r4", "r5", "r6", "r7", "r8",
#elif RT_FD_BYTES_1 == 6
#define RT_FD_CLOBBER_B "r2", "r3", "r4", "r5", "r6", "r7",
#elif RT_FD_BYTES_1 == 5
#define RT_FD_CLOBBER_B "r2", "r3", "r4", "r5", "r6",
#elif RT_FD_BYTES_1 == 4
#define RT_FD_CLOBBER_B "r2", "r3", "r4", "r5",
#elif RT_FD_BYTES_1 == 3
#define RT_FD_CLOBBER_B "r2", "r3", "r4",
#elif RT_FD_BYTES_1 == 2
#define RT_FD_CLOBBER_B "r2", "r3",
#else
#define RT_FD_CLOBBER_B "r2",
#endif
#define RT_FD_SUM0 "rt_fd_sum 0, 8, %[w1], 18, 2, %[sg0]\n\t"
#define RT_FD_SUM1 "rt_fd_sum 1, %[w1], %[w2], 2, 18, %[sg1]\n\t"
#define RT_FD_SUM2 "rt_fd_sum 2, %[w2], %[w3], 18, 2, %[sg2]\n\t"
#define RT_FD_SUM3 "rt_fd_sum 3, %[w3], %[w4], 2, 18, %[sg3]\n\t"
#define RT_FD_SUM4 "rt_fd_sum 4, %[w4], %[w5], 18, 2, %[sg4]\n\t"
/* qd from the old D1 in B, qdd from the old D2 in A (Y is past q_des[j] by then). */
#define RT_FD_STORE_QD "rt_fd_store %[qdo], %[qdb], %[w1], 2\n\t"
#define RT_FD_STORE_QDD "rt_fd_store %[qddo], %[qddb], %[w2], 18\n\t"

static inline void rt_fd_step(pieces_fd_t *p, armloop_inputs_t *in)
{
    int32_t *y = in->q_des;
    uint8_t n = ARMLOOP_N_JOINTS;
    __asm__ __volatile__(
        RT_FD_MACROS
        "rjmp 1f\n\t"
        /* degree 0: qd from D1 in memory, then as degree 1 */
        "8:\n\t"
        "rt_fd_copy %[qdo], 8, %[qdb], %[w1]\n\t"
        /* degree 1: qdd from D2 in memory */
        "9:\n\t"
        "rt_fd_copy %[qddo], 16, %[qddb], %[w2]\n\t"
        "rjmp 7f\n\t"
        /* degree other than 5: the sums up to the degree (more than 5: all five) */
        "3:\n\t"
        "tst r26\n\t"
        "breq 8b\n\t"
        RT_FD_SUM0 RT_FD_STORE_QD
        "dec r26\n\t"
        "breq 9b\n\t"
        RT_FD_SUM1 RT_FD_STORE_QDD
        "dec r26\n\t"
        "brne .+2\n\t"
        "rjmp 7f\n\t"
        RT_FD_SUM2
        "dec r26\n\t"
        "brne .+2\n\t"
        "rjmp 7f\n\t"
        RT_FD_SUM3
        "dec r26\n\t"
        "brne .+2\n\t"
        "rjmp 7f\n\t"
        RT_FD_SUM4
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
        RT_FD_SUM0 RT_FD_STORE_QD /* D0 += D1: the old D1 stays in B */
        RT_FD_SUM1 RT_FD_STORE_QDD /* D1 += D2: the old D2 stays in A */
        RT_FD_SUM2 RT_FD_SUM3 RT_FD_SUM4
        "7:\n\t"
        "adiw r30, %[stride]\n\t"
        "dec %[n]\n\t"
        "breq .+2\n\t"
        "rjmp 1b\n\t"
        RT_FD_PURGE
        : "+z"(p), "+y"(y), [n] "+r"(n)
        : [stride] "I"(sizeof(pieces_fd_t)), [qdo] "I"(RT_FD_QD_DISP),
          [qddo] "I"(RT_FD_QDD_DISP), [qdb] "n"(ARMLOOP_QD_SHIFT / 8),
          [qddb] "n"(ARMLOOP_QDD_SHIFT / 8), [w1] "n"(RT_FD_BYTES_1), [w2] "n"(RT_FD_BYTES_2),
          [w3] "n"(RT_FD_BYTES_3), [w4] "n"(RT_FD_BYTES_4), [w5] "n"(RT_FD_BYTES_5),
          [sg0] "n"(RT_FD_SG0), [sg1] "n"(RT_FD_SG1),
          [sg2] "n"(RT_FD_BYTES_3 < RT_FD_BYTES_2), [sg3] "n"(RT_FD_BYTES_4 < RT_FD_BYTES_3),
          [sg4] "n"(RT_FD_BYTES_5 < RT_FD_BYTES_4)
        : "r18", "r19", "r20", "r21", "r22", "r23", "r24", "r25", "r26", "r27",
          RT_FD_CLOBBER_B "memory");
}
#else
static inline void rt_fd_step(pieces_fd_t *p, armloop_inputs_t *in)
{
    uint8_t j;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
        in->qd_des[j] = RT_FD_D1_BITS(&p[j], ARMLOOP_QD_SHIFT);
        in->qdd_des[j] = RT_FD_D2_BITS(&p[j], ARMLOOP_QDD_SHIFT);
    }
    pieces_fd_step_n(p, ARMLOOP_N_JOINTS, in->q_des);
}
#endif

#endif
