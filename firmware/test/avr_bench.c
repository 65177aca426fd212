/* AVR test program: runs the integer code on pseudo-random vectors, reports inputs
 * and results over UART0 (1 Mbaud) and brackets each call under test with marker
 * writes (GPIOR0 = span id at entry, GPIOR1 = span id at exit) that the simavr
 * runner (hil/cycles.c) turns into cycle counts. GPIOR2 = 0 signals the end.
 *
 * Records (little-endian): 'F' fd vector, 'H' Horner vector, 'T' trig vector,
 * 'E' end. Layouts: hil/cycles.py. */
#include <avr/io.h>
#include <avr/interrupt.h>
#include <avr/sleep.h>
#include <stdint.h>

#include "pieces.h"
#include "probe_io.h"
#include "trig.h"

#ifndef BENCH_FD_VECTORS
#define BENCH_FD_VECTORS 240
#endif
#ifndef BENCH_HORNER_VECTORS
#define BENCH_HORNER_VECTORS 240
#endif
#ifndef BENCH_TRIG_VECTORS
#define BENCH_TRIG_VECTORS 400
#endif
#define BENCH_STEPS 6
#define BENCH_JOINTS 6

enum {
    SPAN_EMPTY = 0,
    SPAN_FD3 = 1,
    SPAN_FD5 = 2,
    SPAN_FD_OTHER = 3,
    SPAN_HORNER3 = 4,
    SPAN_HORNER5 = 5,
    SPAN_HORNER_OTHER = 6,
    SPAN_SIN = 7,
    SPAN_FD5_6JOINTS = 8,
    SPAN_HORNER5_6JOINTS = 9,
    SPAN_FD5_6JOINTS_CHAINED = 10
};

#define BARRIER() __asm__ __volatile__("" ::: "memory")
#define SPAN_BEGIN(id) do { BARRIER(); GPIOR0 = (id); BARRIER(); } while (0)
#define SPAN_END(id) do { BARRIER(); GPIOR1 = (id); BARRIER(); } while (0)

static uint64_t rng64(void)
{
    uint64_t hi = rng32();
    return (hi << 32) | rng32();
}

static void uart_init(void)
{
    UBRR0H = 0;
    UBRR0L = 0; /* 16 MHz / (16 * (0 + 1)) = 1 Mbaud, exact */
    UCSR0A = 0;
    UCSR0B = (uint8_t)(1 << TXEN0);
    UCSR0C = (uint8_t)((1 << UCSZ01) | (1 << UCSZ00));
}

static void put(uint8_t b)
{
    while (!(UCSR0A & (1 << UDRE0))) {
    }
    UDR0 = b;
}

static void put_bytes(const void *p, uint8_t n)
{
    const uint8_t *b = (const uint8_t *)p;
    while (n--) {
        put(*b++);
    }
}

static int64_t random_diff(void)
{
    /* Mixed magnitudes and both signs: an arithmetic shift by 0..63 bits. */
    return (int64_t)rng64() >> (rng32() & 63u);
}

static void bench_fd(void)
{
    static const uint8_t degrees[] = {3, 5, 0, 1, 2, 4};
    pieces_fd_t p;
    int64_t diffs[PIECES_MAX_DEGREE + 1];
    uint16_t v;
    uint8_t i, s;
    for (v = 0; v < BENCH_FD_VECTORS; v++) {
        uint8_t degree = v < 2 * BENCH_FD_VECTORS / 3 ? (uint8_t)(v & 1 ? 5 : 3)
                                                       : degrees[v % sizeof degrees];
        uint8_t id = degree == 3 ? SPAN_FD3 : degree == 5 ? SPAN_FD5 : SPAN_FD_OTHER;
        for (i = 0; i <= PIECES_MAX_DEGREE; i++) {
            diffs[i] = random_diff();
        }
        pieces_fd_load(&p, diffs, degree);
        put('F');
        put(degree);
        put_bytes(diffs, sizeof diffs);
        for (s = 0; s < BENCH_STEPS; s++) {
            int32_t out;
            if (v & 2) { /* every other pair through the chained stepper, one joint */
                pieces_fd_step_n(&p, 1, &out);
            } else {
                SPAN_BEGIN(id);
                out = pieces_fd_step(&p);
                SPAN_END(id);
            }
            put_bytes(&out, sizeof out);
        }
        put_bytes(p.d, sizeof p.d);
    }
}

static void bench_horner(void)
{
    pieces_horner_t p;
    int32_t b[PIECES_MAX_DEGREE + 1];
    uint16_t v;
    uint8_t i, s;
    for (v = 0; v < BENCH_HORNER_VECTORS; v++) {
        uint8_t degree = v < 2 * BENCH_HORNER_VECTORS / 3 ? (uint8_t)(v & 1 ? 5 : 3)
                                                           : (uint8_t)(v % 6);
        uint8_t shift = (uint8_t)(1 + rng32() % 16u);
        uint16_t u0 = (uint16_t)rng32();
        uint8_t id = degree == 3 ? SPAN_HORNER3 : degree == 5 ? SPAN_HORNER5
                                                              : SPAN_HORNER_OTHER;
        for (i = 0; i <= PIECES_MAX_DEGREE; i++) {
            b[i] = (int32_t)rng32() >> (rng32() & 31u);
        }
        pieces_horner_load(&p, b, degree, shift);
        p.u = u0;
        put('H');
        put(degree);
        put(shift);
        put_bytes(&u0, sizeof u0);
        put_bytes(b, sizeof b);
        for (s = 0; s < BENCH_STEPS; s++) {
            int32_t out;
            SPAN_BEGIN(id);
            out = pieces_horner_step(&p);
            SPAN_END(id);
            put_bytes(&out, sizeof out);
        }
    }
}

static void bench_trig(void)
{
    uint16_t v;
    for (v = 0; v < BENCH_TRIG_VECTORS; v++) {
        uint16_t a = v < 16 ? (uint16_t)(v * 4096u + (v & 1)) : (uint16_t)rng32();
        int16_t s, c;
        SPAN_BEGIN(SPAN_SIN);
        s = trig_sin_q15(a);
        SPAN_END(SPAN_SIN);
        c = trig_cos_q15(a);
        put('T');
        put_bytes(&a, sizeof a);
        put_bytes(&s, sizeof s);
        put_bytes(&c, sizeof c);
    }
}

static void bench_six_joints(void)
{
    static pieces_fd_t fd[BENCH_JOINTS];
    static pieces_horner_t hp[BENCH_JOINTS];
    int64_t diffs[PIECES_MAX_DEGREE + 1];
    int32_t b[PIECES_MAX_DEGREE + 1];
    volatile uint32_t sink;
    uint8_t j, i, s;
    for (j = 0; j < BENCH_JOINTS; j++) {
        for (i = 0; i <= PIECES_MAX_DEGREE; i++) {
            diffs[i] = random_diff();
            b[i] = (int32_t)rng32() >> 8;
        }
        pieces_fd_load(&fd[j], diffs, 5);
        pieces_horner_load(&hp[j], b, 5, 10);
    }
    for (s = 0; s < 16; s++) {
        uint32_t acc = 0;
        SPAN_BEGIN(SPAN_FD5_6JOINTS);
        for (j = 0; j < BENCH_JOINTS; j++) {
            acc += (uint32_t)pieces_fd_step(&fd[j]);
        }
        SPAN_END(SPAN_FD5_6JOINTS);
        sink = acc;
        acc = 0;
        SPAN_BEGIN(SPAN_HORNER5_6JOINTS);
        for (j = 0; j < BENCH_JOINTS; j++) {
            acc += (uint32_t)pieces_horner_step(&hp[j]);
        }
        SPAN_END(SPAN_HORNER5_6JOINTS);
        sink = acc;
    }
    (void)sink;
}

/* Six degree-5 pieces side by side through pieces_fd_step_n (pieces.c; the runtime's
 * own pass is rt_fd_step of fd_step.h): timed, and each joint reported as an 'F' record (its stride and registers checked). */
static void bench_six_joints_chained(void)
{
    static pieces_fd_t fd[BENCH_JOINTS];
    int64_t diffs[PIECES_MAX_DEGREE + 1];
    int32_t outs[BENCH_STEPS][BENCH_JOINTS];
    uint32_t rng_start = rng_state; /* replayed for the records: no copy of the inputs */
    uint8_t j, i, s;
    for (j = 0; j < BENCH_JOINTS; j++) {
        for (i = 0; i <= PIECES_MAX_DEGREE; i++) {
            diffs[i] = random_diff();
        }
        pieces_fd_load(&fd[j], diffs, 5);
    }
    for (s = 0; s < BENCH_STEPS; s++) {
        SPAN_BEGIN(SPAN_FD5_6JOINTS_CHAINED);
        pieces_fd_step_n(fd, BENCH_JOINTS, outs[s]);
        SPAN_END(SPAN_FD5_6JOINTS_CHAINED);
    }
    rng_state = rng_start;
    for (j = 0; j < BENCH_JOINTS; j++) {
        for (i = 0; i <= PIECES_MAX_DEGREE; i++) {
            diffs[i] = random_diff();
        }
        put('F');
        put(5);
        put_bytes(diffs, sizeof diffs);
        for (s = 0; s < BENCH_STEPS; s++) {
            put_bytes(&outs[s][j], sizeof outs[s][j]);
        }
        put_bytes(fd[j].d, sizeof fd[j].d);
    }
}

int main(void)
{
    uint8_t i;
    MCUSR = 0;
    uart_init();
    for (i = 0; i < 32; i++) {
        SPAN_BEGIN(SPAN_EMPTY);
        SPAN_END(SPAN_EMPTY);
    }
    bench_fd();
    bench_horner();
    bench_trig();
    bench_six_joints();
    bench_six_joints_chained();
    put('E');
    while (!(UCSR0A & (1 << UDRE0))) {
    }
    GPIOR2 = 0;
    cli();
    sleep_enable();
    for (;;) {
        sleep_cpu();
    }
}
