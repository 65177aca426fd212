/* Scripted stimulus at the pins; see stimulus.h. */
#include "stimulus.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "avr_adc.h"
#include "avr_ioport.h"
#include "sim_cycle_timers.h"
#include "sim_io.h"
#include "sim_irq.h"

#include "plant_pins.h"

#define MAX_ADC 8
#define MAX_QUAD 8
#define MAX_PEEK 32

typedef struct {
    char port;
    uint8_t bit_a, bit_b;
    avr_irq_t *a, *b;
    long steps_left;
    int dir;
    int state;         /* position in the Gray sequence 00 10 11 01 (A, B) */
    uint64_t period;
    uint64_t next_due; /* emulated time (the rig's clock) of the next step */
    avr_t *avr;
} stim_quad_t;

static struct {
    int channel;
    uint32_t mv;
} adcs[MAX_ADC];
static int n_adcs;
static stim_quad_t quads[MAX_QUAD];
static int n_quads;
static unsigned peeks[MAX_PEEK];
static int n_peeks;
static uint64_t (*now)(void);

static const uint8_t gray_a[4] = {0, 1, 1, 0};
static const uint8_t gray_b[4] = {0, 0, 1, 1};

/* A decimal (or 0x hex) number that ends at *end; 0 on success. */
static int number(const char *s, char end, long long lo, long long hi, long long *out,
                  const char **next)
{
    char *e;
    long long v = strtoll(s, &e, 0);
    if (e == s || *e != end || v < lo || v > hi) {
        return -1;
    }
    *out = v;
    *next = end ? e + 1 : e;
    return 0;
}

static int parse_adc(const char *s)
{
    long long ch, mv;
    if (n_adcs == MAX_ADC || number(s, ':', 0, 15, &ch, &s) || number(s, 0, 0, 1000000, &mv, &s)) {
        return -1;
    }
    adcs[n_adcs].channel = (int)ch;
    adcs[n_adcs].mv = (uint32_t)mv;
    n_adcs++;
    return 0;
}

static int parse_quad(const char *s)
{
    stim_quad_t *q = &quads[n_quads];
    long long a, b, steps, period, at;
    char port = s[0];
    if (n_quads == MAX_QUAD || port == 0 || pins_port_addr(port) == 0 || s[1] != ':') {
        return -1;
    }
    if (number(s + 2, ':', 0, 7, &a, &s) || number(s, ':', 0, 7, &b, &s) ||
        number(s, ':', -1000000000LL, 1000000000LL, &steps, &s) ||
        number(s, ':', 1, 1LL << 40, &period, &s) || number(s, 0, 0, 1LL << 50, &at, &s) ||
        a == b) {
        return -1;
    }
    memset(q, 0, sizeof *q);
    q->port = port;
    q->bit_a = (uint8_t)a;
    q->bit_b = (uint8_t)b;
    q->dir = steps < 0 ? -1 : 1;
    q->steps_left = (long)(steps < 0 ? -steps : steps);
    q->period = (uint64_t)period;
    q->next_due = (uint64_t)at;
    q->state = 2; /* rest at A = B = 1, as an idle encoder on pull-ups */
    n_quads++;
    return 0;
}

static int parse_peek(const char *s)
{
    long long a;
    if (n_peeks == MAX_PEEK || number(s, 0, 0, 0xFFFF, &a, &s)) {
        return -1;
    }
    peeks[n_peeks++] = (unsigned)a;
    return 0;
}

int stim_option(const char *arg, const char *value, int *index)
{
    int bad;
    if (value == NULL) {
        return 0;
    }
    if (!strcmp(arg, "--adc")) {
        bad = parse_adc(value);
    } else if (!strcmp(arg, "--quad")) {
        bad = parse_quad(value);
    } else if (!strcmp(arg, "--peek")) {
        bad = parse_peek(value);
    } else {
        return 0;
    }
    if (bad) {
        fprintf(stderr, "rig: bad %s %s (--adc CH:MV, --quad PORT:A:B:STEPS:PERIOD:AT, "
                        "--peek ADDR; at most %d, %d and %d)\n",
                arg, value, MAX_ADC, MAX_QUAD, MAX_PEEK);
        exit(2);
    }
    (*index)++;
    return 1;
}

static uint16_t pin_addr(char port)
{
    return (uint16_t)(pins_port_addr(port) - 2u);
}

/* The external value first (a PORT write in between re-applies the new level), then
 * the pin IRQs (the PIN bit and the pin-change interrupt). */
static void quad_drive(stim_quad_t *q)
{
    uint8_t a = gray_a[q->state], b = gray_b[q->state];
    pins_drive_input(q->avr, q->port, q->bit_a, a);
    pins_drive_input(q->avr, q->port, q->bit_b, b);
    avr_raise_irq(q->a, a);
    avr_raise_irq(q->b, b);
}

static avr_cycle_count_t quad_step(struct avr_t *avr, avr_cycle_count_t when, void *param)
{
    stim_quad_t *q = param;
    avr_cycle_count_t next;
    if (q->steps_left <= 0) {
        return 0;
    }
    q->state = (q->state + (q->dir > 0 ? 1 : 3)) & 3;
    quad_drive(q);
    q->steps_left--;
    if (q->steps_left <= 0) {
        return 0;
    }
    next = when + q->period;
    q->next_due = (uint64_t)((int64_t)now() + (int64_t)(next - avr->cycle));
    return next;
}

int stim_init(avr_t *avr, uint64_t (*clock)(void))
{
    int i;
    now = clock;
    for (i = 0; i < n_adcs; i++) {
        if (adcs[i].channel >= pins_adc_channels) {
            fprintf(stderr, "rig: --adc %d: this chip has %d ADC channels\n", adcs[i].channel,
                    pins_adc_channels);
            return -1;
        }
        if (plant_uses_adc(adcs[i].channel)) {
            fprintf(stderr, "rig: --adc %d: that channel is a potentiometer joint's\n",
                    adcs[i].channel);
            return -1;
        }
    }
    for (i = 0; i < n_quads; i++) {
        stim_quad_t *q = &quads[i];
        q->avr = avr;
        q->a = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(q->port), q->bit_a);
        q->b = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(q->port), q->bit_b);
        if (q->a == NULL || q->b == NULL) {
            fprintf(stderr, "rig: no port %c\n", q->port);
            return -1;
        }
        if (pins_claim_input(q->port, q->bit_a) || pins_claim_input(q->port, q->bit_b)) {
            fprintf(stderr, "rig: --quad %c:%u:%u: a pin already driven\n", q->port, q->bit_a,
                    q->bit_b);
            return -1;
        }
    }
    for (i = 0; i < n_peeks; i++) {
        if (peeks[i] > avr->ramend) {
            fprintf(stderr, "rig: --peek %u is past the data space (0..%u)\n", peeks[i],
                    (unsigned)avr->ramend);
            return -1;
        }
    }
    return 0;
}

void stim_reset(avr_t *avr)
{
    int i;
    uint64_t t = now();
    for (i = 0; i < n_adcs; i++) {
        avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + adcs[i].channel),
                      adcs[i].mv);
    }
    for (i = 0; i < n_quads; i++) {
        stim_quad_t *q = &quads[i];
        uint8_t *pin = &avr->data[pin_addr(q->port)];
        quad_drive(q);
        /* a reset clears the PIN bits while an IRQ raised to its last level is filtered */
        *pin = (uint8_t)((*pin & ~(1u << q->bit_a) & ~(1u << q->bit_b)) |
                         (gray_a[q->state] << q->bit_a) | (gray_b[q->state] << q->bit_b));
        avr_cycle_timer_cancel(avr, quad_step, q);
        if (q->steps_left > 0) {
            avr_cycle_timer_register(avr, q->next_due > t ? q->next_due - t : 0, quad_step, q);
        }
    }
}

void stim_peek_json(avr_t *avr, char *buf, int size)
{
    int i, o;
    buf[0] = 0;
    if (n_peeks == 0 || size < 16) {
        return;
    }
    o = snprintf(buf, (size_t)size, "\"peek\":{");
    for (i = 0; i < n_peeks && o < size - 16; i++) {
        if (avr->data == NULL) { /* simavr frees the core when it halts */
            o += snprintf(buf + o, (size_t)(size - o), "%s\"%u\":null", i ? "," : "", peeks[i]);
        } else {
            o += snprintf(buf + o, (size_t)(size - o), "%s\"%u\":%u", i ? "," : "", peeks[i],
                          (unsigned)avr->data[peeks[i]]);
        }
    }
    snprintf(buf + o, (size_t)(size - o), "},");
}
