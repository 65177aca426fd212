/* The HIL rig: an emulated Arduino Uno (ATmega328P, 16 MHz) or Mega 2560 (ATmega2560,
 * --mcu atmega2560) on Debian's libsimavr.
 *
 *   rig [--mcu MCU] --elf APP.elf [options]              application mode
 *   rig --board --bootloader OPTIBOOT.hex --flash FILE   board mode (ATmega328P only)
 *
 * Application mode runs an ELF (or, with --hex, an Intel hex image at 0) from reset.
 * Board mode is a Uno: Optiboot at 0x7E00 is the reset vector (BOOTRST), the rest of
 * the flash lives in FILE and is written back whenever it changed (at every reset
 * and at exit), so a flashed program survives a restart of the rig.
 *
 * UART0 is bridged to a pty (simavr's uart_pty part). The control channel is
 * stdout, one JSON object per line ("event" names it); everything libsimavr prints
 * goes to stderr. Commands come on stdin, one per line:
 *   reset            external reset (EXTRF), what the Uno's DTR line does
 *   hold             keep the chip in reset until the next "reset" (or port open)
 *   stats            emit a "stats" event now
 *   clear-stats      start the span and tick statistics afresh (e.g. after a boot)
 *   peek ADDR [LEN]  emit a "peek" event with LEN (default 1, at most 64) data-space bytes
 *   pace realtime|free
 *   quit             save the flash, report and exit 0
 * End of stdin is "quit". With --reset-on-open, a client opening the pty (seen by
 * inotify on the pty's device node) resets the chip as the Uno's auto-reset does.
 *
 * Inputs: the plant at the pins (plant_pins.h: --joint, --input, --lockstep, --watch) and a
 * scripted stimulus (stimulus.h: --adc CH:MV, --quad PORT:A:B:STEPS:PERIOD:AT, and
 * --peek ADDR, data-space bytes reported in the exit event).
 *
 * Markers: a write of id to GPIOR0 opens span id, a write of id to GPIOR1 closes
 * it. The tick span (--tick-span, default 1, the runtime's Timer1 ISR) also gets
 * start-time statistics: interval, deviation from the nominal period grid and
 * latency from the Timer1 compare-A interrupt request, and the cycles other interrupt
 * handlers (the UART's, pin changes) ran nested inside it (simavr's per-vector "running"
 * signal): worst_cycles includes them, exclusive_worst_cycles does not. A write to
 * GPIOR2 ends the run with that code.
 *
 * --clock-file FILE: the emulated time, cycles since power-up as a little-endian uint64
 * at offset 0 of FILE (shared mapping), updated every 250 us of emulated time, so a host
 * can run its timers on the board's clock (the emulator is slower than real time).
 *
 * Exit status: 0 clean (quit, end of stdin, --max-cycles reached, GPIOR2 = 0),
 * 2 usage or load error, 3 GPIOR2 non-zero, 4 crashed or halted, 5 hang,
 * 6 watchdog reset of the application (unless --allow-watchdog). */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/inotify.h>
#include <sys/mman.h>
#include <time.h>
#include <unistd.h>

#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_hex.h"
#include "sim_interrupts.h"
#include "sim_io.h"
#include "sim_irq.h"
#include "uart_pty.h"

#include "plant_pins.h"
#include "stimulus.h"

#define F_CPU 16000000u
#define FLASH_MAX 262144u
#define ADDR_GPIOR0 0x3E
#define ADDR_GPIOR1 0x4A
#define ADDR_GPIOR2 0x4B
#define ADDR_MCUSR 0x54
#define ADDR_TCCR1B 0x81
#define ADDR_OCR1AL 0x88
#define ADDR_OCR1AH 0x89
#define MCUSR_PORF 0x01
#define MCUSR_EXTRF 0x02
#define MCUSR_WDRF 0x08
#define N_SPANS 256
#define HOUSEKEEPING_CYCLES 4000u /* 250 us of emulated time */

/* What differs between the chips the rig emulates; the I/O registers it uses (GPIOR0-2,
 * MCUSR, Timer1) sit at the same data addresses on both. */
typedef struct {
    const char *name;
    uint32_t flash;           /* bytes */
    uint32_t boot_start;      /* byte address of the boot section board mode uses */
    int vector_timer1_compa;  /* interrupt vector number */
    int adc_channels;
    int pcint_vector0;        /* vector number of PCINT0 */
} mcu_t;

static const mcu_t mcus[] = {
    {"atmega328p", 32768u, 0x7E00u, 11, 8, 3},
    {"atmega2560", 262144u, 0x3E000u, 17, 16, 9},
};
static const mcu_t *mcu = &mcus[0];
#define FLASH_SIZE (mcu->flash)
#define BOOT_START (mcu->boot_start)

enum { RC_OK = 0, RC_USAGE = 2, RC_EXIT_CODE = 3, RC_CRASH = 4, RC_HANG = 5, RC_WATCHDOG = 6 };

typedef struct {
    uint64_t count, min, max, sum;
    uint64_t start;
    int open;
} span_t;

/* Start-time statistics of the tick span. */
typedef struct {
    uint64_t period;       /* nominal period in cycles, 0 until known */
    int period_given;      /* from --period, not from the Timer1 registers */
    uint64_t n;            /* ticks since the grid started */
    uint64_t first, last;  /* start cycles */
    int64_t dev_min, dev_max;
    double dev_sum, dev_sq;
    uint64_t int_min, int_max;
    uint64_t skipped;      /* whole periods without a tick start */
    uint64_t match;        /* cycle of the last compare-A request */
    int match_valid;
    uint64_t lat_n, lat_min, lat_max, lat_sum;
} tick_t;

static avr_t *avr;
static FILE *ctl;
static uart_pty_t pty;
static span_t spans[N_SPANS];
static tick_t tick;
static uint64_t unmatched;
/* Interrupt handlers nested inside the open tick span: depth, start of the outermost,
 * cycles so far in this tick; per tick the exclusive cycles (span less nested). */
static int nested_depth;
static uint64_t nested_start, nested_cycles;
static uint64_t excl_max, excl_sum, excl_count, nested_max;
static int tick_span = 1;
static uint64_t ticks_since_reset;

/* Emulated time keeps counting across resets (simavr may restart avr->cycle). */
static uint64_t cycle_base;
static uint64_t last_raw_cycle;

static int board_mode;
static const char *flash_path;
static uint8_t saved_flash[FLASH_MAX];
static int realtime;
static struct timespec pace_wall0;
static uint64_t pace_cycle0;
static uint64_t lag_max_ns;

static int exit_requested, exit_code_written = -1;
static int reset_requested, reset_hold, core_reset_seen, our_reset;
static uint64_t resets_external, resets_watchdog, resets_other;
static int allow_watchdog;
static uint64_t app_start; /* cycle at which the application started after the last reset */
static int app_running;
/* The application's lowest stack pointer since the rig started (0xFFFF: none seen yet):
 * checked after every instruction, so every push and vectoring is in it. */
static uint16_t stack_min_sp = 0xFFFFu;

static uint64_t hang_periods, first_tick_cycles, stall_cycles, max_cycles;
static uint32_t stall_pc = 0xFFFFFFFFu;
static uint64_t stall_since;
static FILE *uart_log;
static volatile uint64_t *clock_map;

static void (*core_reset)(struct avr_t *);

static uint64_t now_cycles(void)
{
    if (avr->cycle < last_raw_cycle) {
        cycle_base += last_raw_cycle;
    }
    last_raw_cycle = avr->cycle;
    return cycle_base + avr->cycle;
}

static void emit(const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    vfprintf(ctl, fmt, ap);
    va_end(ap);
    fputc('\n', ctl);
    fflush(ctl);
}

/* ------------------------------------------------------------------ markers */

static uint64_t timer1_period(void)
{
    static const uint16_t presc[8] = {0, 1, 8, 64, 256, 1024, 0, 0};
    uint8_t b = avr->data[ADDR_TCCR1B];
    uint16_t p = presc[b & 7u];
    uint32_t top;
    if (p == 0) {
        return 0;
    }
    if (b & 0x08u) { /* WGM12: CTC, TOP = OCR1A */
        top = (uint32_t)avr->data[ADDR_OCR1AL] | ((uint32_t)avr->data[ADDR_OCR1AH] << 8);
    } else {
        top = 0xFFFFu;
    }
    return (uint64_t)(top + 1u) * p;
}

static void tick_grid_restart(void)
{
    if (!tick.period_given) {
        tick.period = 0;
    }
    tick.n = 0;
    tick.match_valid = 0;
}

static void tick_start(uint64_t t)
{
    int64_t dev;
    uint64_t k;
    if (!tick.period_given) {
        uint64_t p = timer1_period();
        if (p != tick.period) {
            tick.period = p;
            tick.n = 0;
        }
    }
    if (tick.match_valid && t >= tick.match) {
        uint64_t lat = t - tick.match;
        if (tick.lat_n == 0 || lat < tick.lat_min) {
            tick.lat_min = lat;
        }
        if (lat > tick.lat_max) {
            tick.lat_max = lat;
        }
        tick.lat_sum += lat;
        tick.lat_n++;
        tick.match_valid = 0;
    }
    ticks_since_reset++;
    if (tick.period == 0) {
        tick.last = t;
        return;
    }
    if (tick.n == 0) {
        tick.first = t;
        tick.last = t;
        tick.n = 1;
        return;
    }
    {
        uint64_t iv = t - tick.last;
        if (tick.n == 1 || iv < tick.int_min) {
            tick.int_min = iv;
        }
        if (iv > tick.int_max) {
            tick.int_max = iv;
        }
        if (iv > tick.period + tick.period / 2) {
            tick.skipped += (iv + tick.period / 2) / tick.period - 1;
        }
    }
    k = (t - tick.first + tick.period / 2) / tick.period;
    dev = (int64_t)(t - tick.first) - (int64_t)(k * tick.period);
    if (tick.n == 1 || dev < tick.dev_min) {
        tick.dev_min = dev;
    }
    if (tick.n == 1 || dev > tick.dev_max) {
        tick.dev_max = dev;
    }
    tick.dev_sum += (double)dev;
    tick.dev_sq += (double)dev * (double)dev;
    tick.last = t;
    tick.n++;
}

static void on_begin(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    uint64_t t = now_cycles();
    (void)a;
    (void)addr;
    (void)param;
    if (spans[v].open) {
        unmatched++;
    }
    spans[v].start = t;
    spans[v].open = 1;
    if (v == tick_span) {
        nested_depth = 0;
        nested_cycles = 0;
        tick_start(t);
        plant_tick_start(avr, t);
    }
}

static void on_end(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    span_t *s = &spans[v];
    uint64_t d;
    (void)a;
    (void)addr;
    (void)param;
    if (!s->open) {
        unmatched++;
        return;
    }
    d = now_cycles() - s->start;
    s->open = 0;
    if (s->count == 0 || d < s->min) {
        s->min = d;
    }
    if (d > s->max) {
        s->max = d;
    }
    s->sum += d;
    s->count++;
    if (v == tick_span) {
        uint64_t t = now_cycles(), next = tick.last + tick.period;
        if (nested_depth > 0) { /* a handler still running (cannot be: the span closes in
                                   the tick's own code); count it up to here */
            nested_cycles += t - nested_start;
            nested_depth = 0;
        }
        if (d - nested_cycles > excl_max) {
            excl_max = d - nested_cycles;
        }
        if (nested_cycles > nested_max) {
            nested_max = nested_cycles;
        }
        excl_sum += d - nested_cycles;
        excl_count++;
        plant_set_next_tick(tick.period && next > t ? next - t : 0);
        plant_tick_end(avr, t);
    }
}

static void on_exit_write(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
    (void)a;
    (void)addr;
    (void)param;
    exit_code_written = v;
}

static void on_compa_pending(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (value) {
        tick.match = now_cycles();
        tick.match_valid = 1;
    }
}

/* Any vector but the tick's starts (value 1) or returns (0) while the tick span is open. */
static void on_vector_running(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (!spans[tick_span].open) {
        return;
    }
    if (value) {
        if (nested_depth++ == 0) {
            nested_start = now_cycles();
        }
    } else if (nested_depth > 0 && --nested_depth == 0) {
        nested_cycles += now_cycles() - nested_start;
    }
}

static void on_uart_byte(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    fputc((int)(value & 0xFFu), uart_log);
    fflush(uart_log);
}

/* ------------------------------------------------------------------ reports */

static void print_stats(const char *event, const char *extra)
{
    int id, first = 1;
    double n = (double)(tick.n > 1 ? tick.n - 1 : 0);
    double mean = n > 0 ? tick.dev_sum / n : 0.0;
    double var = n > 0 ? tick.dev_sq / n - mean * mean : 0.0;
    span_t *ts = &spans[tick_span];

    fprintf(ctl, "{\"event\":\"%s\",%s\"cycles\":%llu,\"seconds\":%.6f,\"unmatched\":%llu,"
                 "\"resets\":{\"external\":%llu,\"watchdog\":%llu,\"other\":%llu},\"spans\":{",
            event, extra, (unsigned long long)now_cycles(), (double)now_cycles() / F_CPU,
            (unsigned long long)unmatched, (unsigned long long)resets_external,
            (unsigned long long)resets_watchdog, (unsigned long long)resets_other);
    for (id = 0; id < N_SPANS; id++) {
        if (spans[id].count) {
            fprintf(ctl,
                    "%s\"%d\":{\"count\":%llu,\"min\":%llu,\"max\":%llu,\"mean\":%.1f,"
                    "\"sum\":%llu}",
                    first ? "" : ",", id, (unsigned long long)spans[id].count,
                    (unsigned long long)spans[id].min, (unsigned long long)spans[id].max,
                    (double)spans[id].sum / (double)spans[id].count,
                    (unsigned long long)spans[id].sum);
            first = 0;
        }
    }
    fprintf(ctl, "},\"tick\":{\"span\":%d,\"count\":%llu,\"period\":%llu,"
                 "\"worst_cycles\":%llu,\"mean_cycles\":%.1f,\"budget_share\":%.4f,"
                 "\"interval_min\":%llu,\"interval_max\":%llu,\"skipped_periods\":%llu,"
                 "\"start_dev_min\":%lld,\"start_dev_max\":%lld,\"jitter_pp\":%lld,"
                 "\"start_dev_std\":%.2f,"
                 "\"latency_min\":%llu,\"latency_max\":%llu,\"latency_mean\":%.1f,"
                 "\"exclusive_worst_cycles\":%llu,\"exclusive_mean_cycles\":%.1f,"
                 "\"nested_worst_cycles\":%llu},"
                 "\"realtime\":%s,\"lag_max_us\":%.1f,"
                 "\"stack\":{\"ramend\":%u,\"min_sp\":%u,\"depth\":%d}}\n",
            tick_span, (unsigned long long)ts->count, (unsigned long long)tick.period,
            (unsigned long long)ts->max, ts->count ? (double)ts->sum / (double)ts->count : 0.0,
            tick.period ? (double)ts->max / (double)tick.period : 0.0,
            (unsigned long long)(tick.n > 1 ? tick.int_min : 0),
            (unsigned long long)(tick.n > 1 ? tick.int_max : 0),
            (unsigned long long)tick.skipped, (long long)(tick.n > 1 ? tick.dev_min : 0),
            (long long)(tick.n > 1 ? tick.dev_max : 0),
            (long long)(tick.n > 1 ? tick.dev_max - tick.dev_min : 0), var > 0 ? sqrt(var) : 0.0,
            (unsigned long long)tick.lat_min, (unsigned long long)tick.lat_max,
            tick.lat_n ? (double)tick.lat_sum / (double)tick.lat_n : 0.0,
            (unsigned long long)excl_max, excl_count ? (double)excl_sum / (double)excl_count : 0.0,
            (unsigned long long)nested_max, realtime ? "true" : "false", (double)lag_max_ns / 1000.0,
            (unsigned)avr->ramend, (unsigned)stack_min_sp,
            stack_min_sp == 0xFFFFu ? 0 : (int)avr->ramend - (int)stack_min_sp);
    fflush(ctl);
}

/* ------------------------------------------------------------------ flash */

static uint32_t flash_used(const uint8_t *f)
{
    uint32_t n = board_mode ? BOOT_START : FLASH_SIZE;
    while (n > 0 && f[n - 1] == 0xFFu) {
        n--;
    }
    return n;
}

static int save_flash(int force)
{
    char tmp[4096];
    FILE *f;
    if (!board_mode || avr->flash == NULL) {
        return 0;
    }
    if (!force && memcmp(saved_flash, avr->flash, FLASH_SIZE) == 0) {
        return 0;
    }
    snprintf(tmp, sizeof tmp, "%s.tmp.%d", flash_path, (int)getpid());
    f = fopen(tmp, "wb");
    if (f == NULL || fwrite(avr->flash, 1, FLASH_SIZE, f) != FLASH_SIZE || fflush(f) != 0 ||
        fsync(fileno(f)) != 0 || fclose(f) != 0 || rename(tmp, flash_path) != 0) {
        emit("{\"event\":\"error\",\"what\":\"cannot write the flash file\",\"errno\":%d}", errno);
        return -1;
    }
    memcpy(saved_flash, avr->flash, FLASH_SIZE);
    emit("{\"event\":\"flash-saved\",\"path\":\"%s\",\"app_bytes\":%u}", flash_path,
         flash_used(avr->flash));
    return 1;
}

static int load_board(const char *boot_hex)
{
    ihex_chunk_p chunks = NULL;
    int n, i;
    FILE *f = fopen(flash_path, "rb");
    memset(avr->flash, 0xFF, FLASH_SIZE);
    if (f != NULL) {
        size_t got = fread(avr->flash, 1, FLASH_SIZE, f);
        fclose(f);
        if (got != FLASH_SIZE) {
            fprintf(stderr, "rig: %s is not a %u-byte flash image\n", flash_path, FLASH_SIZE);
            return -1;
        }
    }
    n = read_ihex_chunks(boot_hex, &chunks);
    if (n <= 0) {
        fprintf(stderr, "rig: cannot read the bootloader %s\n", boot_hex);
        return -1;
    }
    for (i = 0; i < n; i++) {
        if (chunks[i].baseaddr < BOOT_START || chunks[i].baseaddr + chunks[i].size > FLASH_SIZE) {
            fprintf(stderr, "rig: bootloader chunk at 0x%x is outside the boot section\n",
                    chunks[i].baseaddr);
            free_ihex_chunks(chunks);
            return -1;
        }
        memcpy(avr->flash + chunks[i].baseaddr, chunks[i].data, chunks[i].size);
    }
    free_ihex_chunks(chunks);
    memcpy(saved_flash, avr->flash, FLASH_SIZE);
    avr->reset_pc = BOOT_START; /* BOOTRST programmed, as on the Uno */
    avr->codeend = avr->flashend;
    return 0;
}

static int load_app_hex(const char *path)
{
    ihex_chunk_p chunks = NULL;
    int n = read_ihex_chunks(path, &chunks), i;
    if (n <= 0) {
        fprintf(stderr, "rig: cannot read %s\n", path);
        return -1;
    }
    for (i = 0; i < n; i++) {
        if (chunks[i].baseaddr + chunks[i].size > FLASH_SIZE) {
            fprintf(stderr, "rig: %s does not fit the flash\n", path);
            free_ihex_chunks(chunks);
            return -1;
        }
        memcpy(avr->flash + chunks[i].baseaddr, chunks[i].data, chunks[i].size);
    }
    free_ihex_chunks(chunks);
    avr->codeend = avr->flashend;
    return 0;
}

/* ------------------------------------------------------------------ resets */

static void on_core_reset(struct avr_t *a)
{
    core_reset_seen = 1;
    if (core_reset) {
        core_reset(a);
    }
}

static void after_reset(const char *cause, uint32_t from_pc)
{
    uint64_t t = now_cycles();
    int id;
    for (id = 0; id < N_SPANS; id++) {
        spans[id].open = 0;
    }
    tick_grid_restart();
    ticks_since_reset = 0;
    app_running = 0;
    stall_pc = 0xFFFFFFFFu;
    plant_reset(avr);
    stim_reset(avr);
    emit("{\"event\":\"reset\",\"cause\":\"%s\",\"cycle\":%llu,\"from_pc\":%u,\"mcusr\":%u}",
         cause, (unsigned long long)t, from_pc, avr->data[ADDR_MCUSR]);
    save_flash(0);
}

static void external_reset(const char *cause)
{
    uint32_t pc = avr->pc;
    now_cycles();
    our_reset = 1;
    avr_reset(avr);
    our_reset = 0;
    core_reset_seen = 0;
    avr->data[ADDR_MCUSR] |= MCUSR_EXTRF;
    resets_external++;
    after_reset(cause, pc);
}

/* ------------------------------------------------------------------ commands */

static char cmd_buf[1024];
static size_t cmd_len;

static void clear_stats(void)
{
    int id;
    for (id = 0; id < N_SPANS; id++) {
        int open = spans[id].open;
        uint64_t start = spans[id].start;
        memset(&spans[id], 0, sizeof spans[id]);
        spans[id].open = open;
        spans[id].start = start;
    }
    excl_max = excl_sum = excl_count = nested_max = 0;
    unmatched = 0;
    {
        /* kept: the period, and the last tick's start and the pending compare match, which
         * the hang watch and the lockstep's next exchange read (zeroed, a rig in lockstep
         * or with --hang-periods took the next tick for a hang) */
        uint64_t period = tick.period, last = tick.last, match = tick.match;
        int given = tick.period_given, match_valid = tick.match_valid;
        memset(&tick, 0, sizeof tick);
        tick.period = period;
        tick.period_given = given;
        tick.last = last;
        tick.match = match;
        tick.match_valid = match_valid;
    }
}

static void pace_restart(void)
{
    clock_gettime(CLOCK_MONOTONIC, &pace_wall0);
    pace_cycle0 = now_cycles();
}

static void command(char *line)
{
    char *arg;
    int handled;
    while (*line == ' ') {
        line++;
    }
    arg = strchr(line, ' ');
    if (arg) {
        *arg++ = 0;
    }
    if (!strcmp(line, "reset") || !strcmp(line, "reset-bootloader")) {
        reset_requested = 1;
        reset_hold = 0;
    } else if (!strcmp(line, "hold")) {
        reset_hold = 1;
    } else if (!strcmp(line, "stats")) {
        print_stats("stats", "");
    } else if (!strcmp(line, "clear-stats")) {
        clear_stats();
    } else if (!strcmp(line, "peek") && arg) {
        char *end, out[64 * 4 + 1] = "";
        unsigned long a = strtoul(arg, &end, 0), n = *end ? strtoul(end, NULL, 0) : 1, i;
        if (n < 1 || n > 64 || a + n > (unsigned long)avr->ramend + 1u) {
            emit("{\"event\":\"error\",\"what\":\"bad peek (ADDR [LEN], LEN 1-64, inside the "
                 "data space)\",\"command\":\"peek %.32s\"}", arg);
        } else {
            for (i = 0; i < n; i++) {
                snprintf(out + strlen(out), sizeof out - strlen(out), "%s%u", i ? "," : "",
                         avr->data[a + i]);
            }
            emit("{\"event\":\"peek\",\"addr\":%lu,\"cycle\":%llu,\"bytes\":[%s]}", a,
                 (unsigned long long)now_cycles(), out);
        }
    } else if (!strcmp(line, "quit")) {
        exit_requested = 1;
    } else if (!strcmp(line, "pace") && arg) {
        realtime = !strcmp(arg, "realtime");
        pace_restart();
        emit("{\"event\":\"pace\",\"realtime\":%s}", realtime ? "true" : "false");
    } else if ((handled = plant_command(avr, line, arg)) != 0) {
        if (handled == 2) {
            emit("{\"event\":\"error\",\"what\":\"bad pin level (PIN=0|1 of a declared "
                 "--input)\",\"command\":\"%.64s\"}", line);
        }
    } else if (*line) {
        emit("{\"event\":\"error\",\"what\":\"unknown command\",\"command\":\"%.64s\"}", line);
    }
}

/* Read what stdin has; returns -1 at end of file. */
static int poll_stdin(int wait_ms)
{
    struct pollfd p = {0, POLLIN, 0};
    ssize_t r;
    if (poll(&p, 1, wait_ms) <= 0) {
        return 0;
    }
    r = read(0, cmd_buf + cmd_len, sizeof cmd_buf - 1 - cmd_len);
    if (r <= 0) {
        return r == 0 || errno != EINTR ? -1 : 0;
    }
    cmd_len += (size_t)r;
    for (;;) {
        char *nl = memchr(cmd_buf, '\n', cmd_len);
        size_t used;
        if (nl == NULL) {
            if (cmd_len == sizeof cmd_buf - 1) {
                cmd_len = 0; /* an overlong line: drop it */
            }
            break;
        }
        *nl = 0;
        used = (size_t)(nl - cmd_buf) + 1;
        command(cmd_buf);
        memmove(cmd_buf, cmd_buf + used, cmd_len - used);
        cmd_len -= used;
    }
    return 0;
}

/* ------------------------------------------------------------------ loop */

static void no_sleep(avr_t *a, avr_cycle_count_t how_long)
{
    (void)a;
    (void)how_long;
}

static void pace(void)
{
    struct timespec now;
    int64_t emu_ns, wall_ns;
    if (!realtime) {
        return;
    }
    clock_gettime(CLOCK_MONOTONIC, &now);
    emu_ns = (int64_t)((now_cycles() - pace_cycle0) * 1000u / (F_CPU / 1000000u));
    wall_ns = (int64_t)(now.tv_sec - pace_wall0.tv_sec) * 1000000000 +
              (now.tv_nsec - pace_wall0.tv_nsec);
    if (emu_ns > wall_ns + 200000) {
        struct timespec d = {(emu_ns - wall_ns) / 1000000000, (emu_ns - wall_ns) % 1000000000};
        nanosleep(&d, NULL);
    } else if (wall_ns - emu_ns > (int64_t)lag_max_ns) {
        lag_max_ns = (uint64_t)(wall_ns - emu_ns);
    }
}

static int fail(int rc, const char *status, const char *fmt, ...)
{
    char extra[512];
    char peek[512];
    char head[1152];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(extra, sizeof extra, fmt, ap);
    va_end(ap);
    stim_peek_json(avr, peek, sizeof peek);
    snprintf(head, sizeof head, "\"status\":\"%s\",\"rc\":%d,%s,%s", status, rc, extra, peek);
    print_stats("exit", head);
    return rc;
}

/* Hang checks at housekeeping; returns an exit status or -1. */
static int check_hang(uint64_t t)
{
    int in_app = !board_mode || avr->pc < BOOT_START;
    if (in_app && !app_running) {
        app_running = 1;
        app_start = t;
    }
    if (hang_periods && tick.period && ticks_since_reset &&
        t - tick.last > hang_periods * tick.period) {
        return fail(RC_HANG, "hang",
                    "\"reason\":\"no tick for %llu periods\",\"pc\":%u,\"last_tick\":%llu",
                    (unsigned long long)hang_periods, avr->pc, (unsigned long long)tick.last);
    }
    if (first_tick_cycles && app_running && ticks_since_reset == 0 &&
        t - app_start > first_tick_cycles) {
        return fail(RC_HANG, "hang", "\"reason\":\"no first tick within %llu cycles\",\"pc\":%u",
                    (unsigned long long)first_tick_cycles, avr->pc);
    }
    if (stall_cycles) {
        if (avr->pc == stall_pc && !avr->sreg[S_I]) {
            if (t - stall_since > stall_cycles) {
                return fail(RC_HANG, "hang",
                            "\"reason\":\"stuck at one instruction with interrupts off\","
                            "\"pc\":%u",
                            avr->pc);
            }
        } else {
            stall_pc = avr->pc;
            stall_since = t;
        }
    }
    return -1;
}

/* A client opened the pty since the last look (inotify IN_OPEN on its node). */
static int port_opened(int ino)
{
    char buf[4096] __attribute__((aligned(__alignof__(struct inotify_event))));
    ssize_t len;
    int opened = 0;
    char *p;
    if (ino < 0) {
        return 0;
    }
    len = read(ino, buf, sizeof buf);
    for (p = buf; len > 0 && p < buf + len;) {
        struct inotify_event *ev = (struct inotify_event *)p;
        if (ev->mask & IN_OPEN) {
            opened = 1;
        }
        p += sizeof *ev + ev->len;
    }
    return opened;
}

static int run(int ino)
{
    uint64_t next_house = 0;
    for (;;) {
        uint64_t t;
        int state, rc, opened;
        if (reset_hold) {
            if (poll_stdin(20) < 0) {
                exit_requested = 1;
            }
            if (exit_requested) {
                save_flash(0);
                return fail(RC_OK, "ok", "\"reason\":\"quit\"");
            }
            opened = port_opened(ino);
            if (reset_requested || opened) {
                external_reset(reset_requested ? "command" : "port-opened");
                reset_requested = 0;
                reset_hold = 0;
                pace_restart();
            }
            continue;
        }
        state = avr_run(avr);
        if (!board_mode || avr->pc < BOOT_START) {
            uint16_t sp = (uint16_t)(avr->data[R_SPL] | (avr->data[R_SPH] << 8));
            if (sp < stack_min_sp) {
                stack_min_sp = sp;
            }
        }
        if (core_reset_seen && !our_reset) {
            /* a reset from inside the chip: the watchdog (WDRF) or another source */
            int wd = (avr->data[ADDR_MCUSR] & MCUSR_WDRF) != 0;
            uint32_t from = avr->pc;
            core_reset_seen = 0;
            if (wd) {
                resets_watchdog++;
            } else {
                resets_other++;
            }
            after_reset(wd ? "watchdog" : "core", from);
            if (wd && app_running && !allow_watchdog && !board_mode) {
                return fail(RC_WATCHDOG, "watchdog", "\"reason\":\"the watchdog reset the chip\"");
            }
        }
        if (plant_waiting()) {
            char io[1024];
            plant_emit_io(avr, now_cycles(), io, sizeof io);
            emit("%s", io);
            while (plant_waiting() && !exit_requested && !reset_requested) {
                if (poll_stdin(1000) < 0) {
                    exit_requested = 1;
                }
            }
            /* a reset or a quit instead of an answer: now, while the chip is stopped (it
             * would otherwise run on still waiting, with an io event at every instruction) */
            if (exit_requested) {
                save_flash(0);
                return fail(RC_OK, "ok", "\"reason\":\"quit\"");
            }
            if (reset_requested) {
                reset_requested = 0;
                external_reset("command");
                pace_restart();
                continue;
            }
        }
        if (exit_code_written >= 0) {
            save_flash(0);
            return fail(exit_code_written ? RC_EXIT_CODE : RC_OK, "done", "\"exit_code\":%d",
                        exit_code_written);
        }
        if (state == cpu_Crashed || state == cpu_Stopped) {
            return fail(RC_CRASH, "crash", "\"reason\":\"simavr stopped the core\",\"pc\":%u",
                        avr->pc);
        }
        if (state == cpu_Done) {
            return fail(RC_CRASH, "halted", "\"reason\":\"sleep with interrupts off\",\"pc\":%u",
                        avr->pc);
        }
        t = now_cycles();
        if (max_cycles && t >= max_cycles) { /* exact: checked after every instruction */
            save_flash(0);
            return fail(RC_OK, "ok", "\"reason\":\"max cycles\"");
        }
        if (t < next_house) {
            continue;
        }
        next_house = t + HOUSEKEEPING_CYCLES;
        if (clock_map) {
            *clock_map = t;
        }
        rc = check_hang(t);
        if (rc >= 0) {
            return rc;
        }
        if (port_opened(ino)) {
            reset_hold = 0;
            external_reset("port-opened");
            pace_restart();
        }
        if (poll_stdin(0) < 0) {
            exit_requested = 1;
        }
        if (exit_requested) {
            save_flash(0);
            return fail(RC_OK, "ok", "\"reason\":\"quit\"");
        }
        if (reset_requested) {
            reset_requested = 0;
            external_reset("command");
            pace_restart();
        }
        pace();
    }
}

static void usage(void)
{
    fprintf(stderr,
            "usage: rig [--mcu atmega328p|atmega2560]\n"
            "           (--elf FILE | --hex FILE | --board --bootloader HEX --flash FILE)\n"
            "           [--realtime] [--hold] [--reset-on-open] [--tick-span ID]\n"
            "           [--period CYCLES] [--hang-periods N] [--first-tick-cycles C]\n"
            "           [--stall-cycles C] [--max-cycles C] [--allow-watchdog]\n"
            "           [--uart-log FILE] [--clock-file FILE] [plant options, see plant_pins.h]\n"
            "           [--adc CH:MV] [--quad PORT:A:B:STEPS:PERIOD:AT] [--peek ADDR]\n");
}

int main(int argc, char **argv)
{
    const char *elf = NULL, *hex = NULL, *boot = NULL, *uart_log_path = NULL;
    int reset_on_open = 0, hold = 0, i, ino = -1, rc;
    elf_firmware_t fw;

    for (i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *v = i + 1 < argc ? argv[i + 1] : NULL;
#define TAKE() (i++, v)
        if (!strcmp(a, "--elf") && v) {
            elf = TAKE();
        } else if (!strcmp(a, "--mcu") && v) {
            size_t m;
            const char *name = TAKE();
            for (m = 0; m < sizeof mcus / sizeof mcus[0] && strcmp(name, mcus[m].name); m++) {
            }
            if (m == sizeof mcus / sizeof mcus[0]) {
                fprintf(stderr, "rig: unknown --mcu %s (atmega328p or atmega2560)\n", name);
                return RC_USAGE;
            }
            mcu = &mcus[m];
        } else if (!strcmp(a, "--hex") && v) {
            hex = TAKE();
        } else if (!strcmp(a, "--board")) {
            board_mode = 1;
        } else if (!strcmp(a, "--bootloader") && v) {
            boot = TAKE();
        } else if (!strcmp(a, "--flash") && v) {
            flash_path = TAKE();
        } else if (!strcmp(a, "--realtime")) {
            realtime = 1;
        } else if (!strcmp(a, "--hold")) {
            hold = 1;
        } else if (!strcmp(a, "--reset-on-open")) {
            reset_on_open = 1;
        } else if (!strcmp(a, "--allow-watchdog")) {
            allow_watchdog = 1;
        } else if (!strcmp(a, "--tick-span") && v) {
            tick_span = atoi(TAKE()) & 0xFF;
        } else if (!strcmp(a, "--period") && v) {
            tick.period = strtoull(TAKE(), NULL, 10);
            tick.period_given = tick.period != 0;
        } else if (!strcmp(a, "--hang-periods") && v) {
            hang_periods = strtoull(TAKE(), NULL, 10);
        } else if (!strcmp(a, "--first-tick-cycles") && v) {
            first_tick_cycles = strtoull(TAKE(), NULL, 10);
        } else if (!strcmp(a, "--stall-cycles") && v) {
            stall_cycles = strtoull(TAKE(), NULL, 10);
        } else if (!strcmp(a, "--max-cycles") && v) {
            max_cycles = strtoull(TAKE(), NULL, 10);
        } else if (!strcmp(a, "--uart-log") && v) {
            uart_log_path = TAKE();
        } else if (!strcmp(a, "--clock-file") && v) {
            const char *path = TAKE();
            int fd = open(path, O_RDWR | O_CREAT, 0644);
            void *m;
            if (fd < 0 || ftruncate(fd, 8) != 0 ||
                (m = mmap(NULL, 8, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0)) == MAP_FAILED) {
                perror(path);
                return RC_USAGE;
            }
            close(fd);
            clock_map = m;
            *clock_map = 0;
        } else if (plant_option(a, v, &i) || stim_option(a, v, &i)) {
            /* taken */
        } else {
            usage();
            return RC_USAGE;
        }
#undef TAKE
    }
    if (board_mode ? (boot == NULL || flash_path == NULL || elf || hex) : ((elf == NULL) == (hex == NULL))) {
        usage();
        return RC_USAGE;
    }
    if (board_mode && mcu != &mcus[0]) {
        fprintf(stderr, "rig: board mode (a bootloader) is for the atmega328p only\n");
        return RC_USAGE;
    }

    /* The control channel keeps the real stdout; libsimavr's chatter goes to stderr. */
    ctl = fdopen(dup(1), "w");
    if (ctl == NULL || dup2(2, 1) < 0) {
        perror("rig: control channel");
        return RC_USAGE;
    }
    setvbuf(stdout, NULL, _IOLBF, 0);

    avr = avr_make_mcu_by_name(mcu->name);
    if (avr == NULL) {
        fprintf(stderr, "rig: simavr has no %s\n", mcu->name);
        return RC_USAGE;
    }
    avr_init(avr);
    avr->log = LOG_ERROR;
    avr->gdb_port = 0;
    if (elf) {
        memset(&fw, 0, sizeof fw);
        if (elf_read_firmware(elf, &fw) != 0) {
            fprintf(stderr, "rig: cannot read %s\n", elf);
            return RC_USAGE;
        }
        fw.frequency = F_CPU;
        snprintf(fw.mmcu, sizeof fw.mmcu, "%s", mcu->name);
        avr_load_firmware(avr, &fw);
    } else if (hex) {
        if (load_app_hex(hex) != 0) {
            return RC_USAGE;
        }
    } else if (load_board(boot) != 0) {
        return RC_USAGE;
    }
    avr->frequency = F_CPU;
    avr->sleep = no_sleep; /* the rig paces itself (or not) */
    core_reset = avr->reset;
    avr->reset = on_core_reset;

    if (uart_log_path) {
        uart_log = fopen(uart_log_path, "wb");
        if (uart_log == NULL) {
            perror(uart_log_path);
            return RC_USAGE;
        }
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                                on_uart_byte, NULL);
    }
    uart_pty_init(avr, &pty);
    uart_pty_connect(&pty, '0');
    {
        /* simavr sleeps the host whenever the firmware polls an empty receiver: that
         * would tie emulated time to the host's scheduler; the rig paces itself. */
        uint32_t flags = 0;
        avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
        flags &= ~(uint32_t)(AVR_UART_FLAG_POLL_SLEEP | AVR_UART_FLAG_STDIO);
        avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    }
    if (pty.pty.s == 0) {
        fprintf(stderr, "rig: no pty\n");
        return RC_USAGE;
    }
    avr_register_io_write(avr, ADDR_GPIOR0, on_begin, NULL);
    avr_register_io_write(avr, ADDR_GPIOR1, on_end, NULL);
    avr_register_io_write(avr, ADDR_GPIOR2, on_exit_write, NULL);
    avr_irq_register_notify(avr_get_interrupt_irq(avr, mcu->vector_timer1_compa), on_compa_pending,
                            NULL);
    pins_adc_channels = mcu->adc_channels;
    pins_pcint_vector0 = mcu->pcint_vector0;
    if (plant_init(avr) != 0 || stim_init(avr, now_cycles) != 0) {
        return RC_USAGE;
    }
    for (i = 0; i < avr->interrupts.vector_count; i++) {
        avr_int_vector_t *vec = avr->interrupts.vector[i];
        if (vec->vector != mcu->vector_timer1_compa) {
            avr_irq_register_notify(vec->irq + AVR_INT_IRQ_RUNNING, on_vector_running, NULL);
        }
    }
    if (reset_on_open) {
        ino = inotify_init1(IN_NONBLOCK | IN_CLOEXEC);
        if (ino < 0 || inotify_add_watch(ino, pty.pty.slavename, IN_OPEN) < 0) {
            fprintf(stderr, "rig: cannot watch %s: %s\n", pty.pty.slavename, strerror(errno));
            return RC_USAGE;
        }
    }

    /* Power-on: the core's reset ran inside avr_init; PORF as the chip sets it. */
    avr_reset(avr);
    core_reset_seen = 0;
    avr->data[ADDR_MCUSR] |= MCUSR_PORF;
    plant_reset(avr); /* the reset cleared the PIN bits of inputs driven high */
    stim_reset(avr);
    reset_hold = hold;
    emit("{\"event\":\"ready\",\"pty\":\"%s\",\"mode\":\"%s\",\"mcu\":\"%s\",\"f_cpu\":%u,"
         "\"pid\":%d,"
         "\"reset_on_open\":%s,\"realtime\":%s,\"hold\":%s,\"joints\":%d,\"inputs\":%d}",
         pty.pty.slavename, board_mode ? "board" : "app", mcu->name, F_CPU, (int)getpid(),
         reset_on_open ? "true" : "false", realtime ? "true" : "false", hold ? "true" : "false",
         plant_joints(), plant_inputs());
    pace_restart();
    rc = run(ino);
    fflush(ctl);
    /* No avr_terminate: uart_pty's thread still holds the core; the process ends here. */
    _exit(rc);
}
