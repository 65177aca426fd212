/* Test link hook for the tick's piece pass (fd_step.h) on simavr: pseudo-random pieces of
 * every degree 0..5 (every difference random, also those past the degree, which
 * rt_fd_step reads for qd/qdd and must not advance), FD_PROBE_STEPS ticks of rt_fd_step
 * each, reported over UART0 (1 Mbaud, polled) for tests/test_runtime.py to recompute.
 *
 * D1..D5 are random within 1/8 of their widths (RT_FD_BYTES_k: three ticks keep them
 * within), of every magnitude and sign; with the chained pass (RT_FD_STEP_ASM) the bytes
 * of each past its width are random as well: the pass must neither read nor write them.
 *
 * Records (little-endian): per trial 'P', then per joint u8 degree, u64 d[6]; per step
 * i32 q_des[n], qd_des[n], qdd_des[n]; then per joint u64 d[6] after the steps.
 * 'E' at the end, then GPIOR2 = 0. */
#include <stdint.h>

#include <avr/io.h>

#define PROBE_RNG_SEED 0x9E3779B9u
#include "probe_io.h"

#include "fd_step.h"
#include "runtime.h"

#ifndef FD_PROBE_TRIALS
#define FD_PROBE_TRIALS 12
#endif
#define FD_PROBE_STEPS 3

static const uint8_t width[PIECES_MAX_DEGREE + 1] = {8u, RT_FD_BYTES_1, RT_FD_BYTES_2,
                                                      RT_FD_BYTES_3, RT_FD_BYTES_4, RT_FD_BYTES_5};

/* In a function of its own: rt_fd_step needs Y, which rt_link_poll's frame takes. */
static __attribute__((noinline)) void step(pieces_fd_t *p, armloop_inputs_t *in)
{
    rt_fd_step(p, in);
}

void rt_link_init(void)
{
    probe_uart_init();
}

void rt_link_poll(void)
{
    static pieces_fd_t p[ARMLOOP_N_JOINTS];
    static armloop_inputs_t in;
    uint8_t t, j, i, k;
    for (t = 0; t < FD_PROBE_TRIALS; t++) {
        tx('P');
        for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
            for (i = 0; i <= PIECES_MAX_DEGREE; i++) {
                /* a spread of magnitudes: the top bits, sign changes and carries */
                uint64_t v = (uint64_t)rng32() << 32 | rng32();
                uint8_t w = width[i], b;
                v >>= rng32() & 63u;
                if (w < 8u) {
                    v &= ((uint64_t)1 << (8u * w - 4u)) - 1u;
                }
                p[j].d[i] = v ^ ((rng32() & 1u) ? ~(uint64_t)0 : 0u);
#ifdef RT_FD_STEP_ASM
                for (b = w; b < 8u; b++) { /* not part of the difference */
                    ((uint8_t *)&p[j].d[i])[b] = (uint8_t)rng32();
                }
#else
                (void)b;
#endif
            }
            p[j].degree = (uint8_t)((t + j) % (PIECES_MAX_DEGREE + 1));
            tx(p[j].degree);
            tx_bytes(p[j].d, sizeof p[j].d);
        }
        for (k = 0; k < FD_PROBE_STEPS; k++) {
            for (j = 0; j < ARMLOOP_N_JOINTS; j++) { /* garbage where the outputs go */
                in.q_des[j] = in.qd_des[j] = in.qdd_des[j] = (int32_t)rng32();
            }
            step(p, &in);
            tx_bytes(in.q_des, sizeof in.q_des);
            tx_bytes(in.qd_des, sizeof in.qd_des);
            tx_bytes(in.qdd_des, sizeof in.qdd_des);
        }
        for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
            tx_bytes(p[j].d, sizeof p[j].d);
        }
    }
    probe_finish();
}
