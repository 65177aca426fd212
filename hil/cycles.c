/* Minimal simavr runner: load an ATmega328P ELF at 16 MHz, run it, count cycles
 * between marker writes and capture UART0.
 *
 *   cycles ELF UART_OUT REPORT MAX_CYCLES
 *
 * Markers: a write of id to GPIOR0 opens span id, a write of id to GPIOR1 closes
 * it; the report holds count/min/max/sum of the cycles per id. A write to GPIOR2
 * ends the run with that exit code. Every UART0 byte goes to UART_OUT.
 * Exit status: 0 done, 3 cycle limit reached, 4 crashed or stopped, 2 usage/load. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_io.h"
#include "sim_irq.h"

#define ADDR_GPIOR0 0x3E
#define ADDR_GPIOR1 0x4A
#define ADDR_GPIOR2 0x4B
#define N_SPANS 256

typedef struct {
    uint64_t count, min, max, sum;
    avr_cycle_count_t start;
    int open;
} span_t;

static span_t spans[N_SPANS];
static FILE *uart_out;
static int done;
static int exit_value;
static uint64_t unmatched;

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

int main(int argc, char **argv)
{
    elf_firmware_t fw;
    avr_t *avr;
    uint32_t flags = 0;
    unsigned long long max_cycles;
    const char *status = "done";
    int state, rc = 0, id;
    FILE *report;

    if (argc != 5) {
        fprintf(stderr, "usage: %s ELF UART_OUT REPORT MAX_CYCLES\n", argv[0]);
        return 2;
    }
    max_cycles = strtoull(argv[4], NULL, 10);
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(argv[1], &fw) != 0) {
        fprintf(stderr, "cycles: cannot read %s\n", argv[1]);
        return 2;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (avr == NULL) {
        fprintf(stderr, "cycles: simavr has no atmega328p\n");
        return 2;
    }
    avr_init(avr);
    avr->log = LOG_ERROR;
    fw.frequency = 16000000;
    strcpy(fw.mmcu, "atmega328p");
    avr_load_firmware(avr, &fw);
    avr->frequency = 16000000;

    uart_out = fopen(argv[2], "wb");
    if (uart_out == NULL) {
        fprintf(stderr, "cycles: cannot write %s\n", argv[2]);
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
        fprintf(stderr, "cycles: cannot write %s\n", argv[3]);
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
    fclose(report);
    avr_terminate(avr);
    return rc;
}
