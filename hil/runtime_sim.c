/* simavr runner for the firmware runtime: the cycle runner of hil/cycles.c (same
 * markers, report and UART capture) plus stimulus at the pins and a final peek.
 *
 *   runtime_sim ELF UART_OUT REPORT MAX_CYCLES [option ...]
 *     adc CH MV                       analog input CH held at MV millivolts (AVcc 5000)
 *     quad PORT A B STEPS PERIOD AT   quadrature on PORT bits A/B: |STEPS| 4x steps
 *                                     (negative: backwards), one per PERIOD cycles,
 *                                     the first at cycle AT; A leads B going forward;
 *                                     both inputs rest high before it
 *     peek ADDR                       report the data-space byte at ADDR at the end
 *
 * Markers: GPIOR0 opens span id, GPIOR1 closes it, GPIOR2 ends the run (exit code).
 * Exit status: 0 done, 3 cycle limit reached, 4 crashed or stopped, 2 usage/load. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "avr_adc.h"
#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_cycle_timers.h"
#include "sim_elf.h"
#include "sim_io.h"
#include "sim_irq.h"

#define ADDR_GPIOR0 0x3E
#define ADDR_GPIOR1 0x4A
#define ADDR_GPIOR2 0x4B
#define N_SPANS 256
#define MAX_QUAD 8
#define MAX_PEEK 32

typedef struct {
    uint64_t count, min, max, sum;
    avr_cycle_count_t start;
    int open;
} span_t;

typedef struct {
    avr_t *avr;
    char port;
    int bit_a, bit_b;
    avr_irq_t *a, *b;
    long steps_left;
    int dir;
    int state; /* position in the Gray sequence 00 10 11 01 (A, B) */
    avr_cycle_count_t period;
} stim_quad_t;

static span_t spans[N_SPANS];
static FILE *uart_out;
static int done;
static int exit_value;
static uint64_t unmatched;
static stim_quad_t quads[MAX_QUAD];
static int n_quads;

static void on_begin(struct avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
    (void)addr;
    (void)param;
    spans[v].start = avr->cycle;
    spans[v].open = 1;
}

static void on_end(struct avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
    span_t *s = &spans[v];
    uint64_t d;
    (void)addr;
    (void)param;
    if (!s->open) {
        unmatched++;
        return;
    }
    d = avr->cycle - s->start;
    s->open = 0;
    if (s->count == 0 || d < s->min) {
        s->min = d;
    }
    if (d > s->max) {
        s->max = d;
    }
    s->sum += d;
    s->count++;
}

static void on_exit_write(struct avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
    (void)avr;
    (void)addr;
    (void)param;
    done = 1;
    exit_value = v;
}

static void on_uart(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    fputc((int)(value & 0xFF), uart_out);
}

static const int gray_a[4] = {0, 1, 1, 0};
static const int gray_b[4] = {0, 0, 1, 1};

/* Tell simavr the inputs are driven from outside: otherwise it re-applies the
 * firmware's pull-ups at every write of the port register and the lines read high. */
static void quad_drive(stim_quad_t *q)
{
    avr_ioport_external_t ext;
    ext.name = (unsigned long)q->port;
    ext.mask = (1u << q->bit_a) | (1u << q->bit_b);
    ext.value = (unsigned)((gray_a[q->state] << q->bit_a) | (gray_b[q->state] << q->bit_b));
    avr_ioctl(q->avr, AVR_IOCTL_IOPORT_SET_EXTERNAL(q->port), &ext);
    avr_raise_irq(q->a, (uint32_t)gray_a[q->state]);
    avr_raise_irq(q->b, (uint32_t)gray_b[q->state]);
}

static avr_cycle_count_t quad_step(struct avr_t *avr, avr_cycle_count_t when, void *param)
{
    stim_quad_t *q = param;
    (void)avr;
    if (q->steps_left <= 0) {
        return 0;
    }
    q->state = (q->state + (q->dir > 0 ? 1 : 3)) & 3;
    quad_drive(q);
    q->steps_left--;
    return q->steps_left > 0 ? when + q->period : 0;
}

int main(int argc, char **argv)
{
    elf_firmware_t fw;
    avr_t *avr;
    uint32_t flags = 0;
    unsigned long long max_cycles;
    const char *status = "done";
    int state, rc = 0, id, i;
    unsigned peek[MAX_PEEK];
    int n_peek = 0;
    FILE *report;

    if (argc < 5) {
        fprintf(stderr, "usage: %s ELF UART_OUT REPORT MAX_CYCLES [option ...]\n", argv[0]);
        return 2;
    }
    max_cycles = strtoull(argv[4], NULL, 10);
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(argv[1], &fw) != 0) {
        fprintf(stderr, "runtime_sim: cannot read %s\n", argv[1]);
        return 2;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (avr == NULL) {
        fprintf(stderr, "runtime_sim: simavr has no atmega328p\n");
        return 2;
    }
    avr_init(avr);
    avr->log = LOG_ERROR;
    fw.frequency = 16000000;
    strcpy(fw.mmcu, "atmega328p");
    avr_load_firmware(avr, &fw);
    avr->frequency = 16000000;
    avr->vcc = avr->avcc = avr->aref = 5000;

    uart_out = fopen(argv[2], "wb");
    if (uart_out == NULL) {
        fprintf(stderr, "runtime_sim: cannot write %s\n", argv[2]);
        return 2;
    }
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)AVR_UART_FLAG_STDIO;
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            on_uart, NULL);
    avr_register_io_write(avr, ADDR_GPIOR0, on_begin, NULL);
    avr_register_io_write(avr, ADDR_GPIOR1, on_end, NULL);
    avr_register_io_write(avr, ADDR_GPIOR2, on_exit_write, NULL);

    for (i = 5; i < argc;) {
        if (!strcmp(argv[i], "adc") && i + 2 < argc) {
            int ch = atoi(argv[i + 1]);
            avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + ch),
                          (uint32_t)atoi(argv[i + 2]));
            i += 3;
        } else if (!strcmp(argv[i], "quad") && i + 6 < argc && n_quads < MAX_QUAD) {
            stim_quad_t *q = &quads[n_quads++];
            char port = argv[i + 1][0];
            long steps = atol(argv[i + 4]);
            q->a = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port), atoi(argv[i + 2]));
            q->b = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port), atoi(argv[i + 3]));
            if (q->a == NULL || q->b == NULL) {
                fprintf(stderr, "runtime_sim: no port %c\n", port);
                return 2;
            }
            q->dir = steps < 0 ? -1 : 1;
            q->steps_left = steps < 0 ? -steps : steps;
            q->period = strtoull(argv[i + 5], NULL, 10);
            /* rest at A = B = 1, as an idle encoder on pull-ups */
            q->avr = avr;
            q->port = port;
            q->bit_a = atoi(argv[i + 2]);
            q->bit_b = atoi(argv[i + 3]);
            q->state = 2;
            quad_drive(q);
            avr_cycle_timer_register(avr, strtoull(argv[i + 6], NULL, 10), quad_step, q);
            i += 7;
        } else if (!strcmp(argv[i], "peek") && i + 1 < argc && n_peek < MAX_PEEK) {
            peek[n_peek++] = (unsigned)strtoul(argv[i + 1], NULL, 0);
            i += 2;
        } else {
            fprintf(stderr, "runtime_sim: bad option %s\n", argv[i]);
            return 2;
        }
    }

    for (;;) {
        state = avr_run(avr);
        if (done) {
            break;
        }
        if (state == cpu_Done || state == cpu_Crashed || state == cpu_Stopped) {
            status = state == cpu_Done ? "halted" : "crashed";
            rc = 4;
            break;
        }
        if (avr->cycle >= max_cycles) {
            status = "timeout";
            rc = 3;
            break;
        }
    }
    fclose(uart_out);

    report = fopen(argv[3], "w");
    if (report == NULL) {
        fprintf(stderr, "runtime_sim: cannot write %s\n", argv[3]);
        return 2;
    }
    fprintf(report, "status %s %d\n", status, exit_value);
    fprintf(report, "cycles %llu\n", (unsigned long long)avr->cycle);
    fprintf(report, "unmatched %llu\n", (unsigned long long)unmatched);
    for (id = 0; id < N_SPANS; id++) {
        if (spans[id].count) {
            fprintf(report, "span %d %llu %llu %llu %llu\n", id,
                    (unsigned long long)spans[id].count, (unsigned long long)spans[id].min,
                    (unsigned long long)spans[id].max, (unsigned long long)spans[id].sum);
        }
    }
    for (i = 0; i < n_peek; i++) {
        fprintf(report, "peek %u %u\n", peek[i], (unsigned)avr->data[peek[i]]);
    }
    fclose(report);
    avr_terminate(avr);
    return rc;
}
