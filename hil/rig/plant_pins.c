/* The arm at the pins; see plant_pins.h. */
#include "plant_pins.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "avr_adc.h"
#include "avr_ioport.h"
#include "avr_timer.h"
#include "sim_cycle_timers.h"
#include "sim_io.h"
#include "sim_irq.h"

#define MAX_JOINTS 8
#define VCC_MV 5000u
#define MAX_WATCH 16
#define MAX_WATCH_BYTES 64
#define MAX_INPUTS 16
#define N_PORTS 12 /* A..L */

typedef struct {
    uint16_t ocr, tccra, tccrb; /* data addresses of the PWM channel (OCR: its low byte) */
    uint8_t com_shift;
    int timer, channel;
    int has_pwm;
    char pwm_port;              /* the output pin, 0 if not given */
    uint8_t pwm_bit;
    char dir_port;
    uint8_t dir_bit;
    int has_enc;
    char a_port, b_port;
    uint8_t a_bit, b_bit;
    int pot;         /* ADC channel, -1 if none */
    int32_t pot_raw; /* the potentiometer's raw value now (power-up: raw=, default 512) */
    /* encoder generator */
    int32_t count, target;
    uint8_t phase;        /* 0..3 along 00 -> 10 -> 11 -> 01 (A leads B: count rises) */
    uint32_t spacing;     /* cycles between edges in this period */
    int timer_on;
    avr_irq_t *a_irq, *b_irq;
    avr_t *avr;
} joint_t;

static int port_index(char port)
{
    return port - 'A';
}

int pins_adc_channels = 8;
int pins_pcint_vector0 = 3;
/* Pin-change interrupts simavr does not model (on the ATmega2560 its ports J and K and
 * pin E0 have none): --pcint PIN=GROUP:BIT (the board file's pcint) per pin; the rig
 * raises PCINTn itself when such a pin changes and its PCMSKn bit is set. */
#define ADDR_PCICR 0x68
#define ADDR_PCIFR 0x3B
#define ADDR_PCMSK0 0x6B
static uint8_t pc_group[N_PORTS][8]; /* group + 1, 0: none given */
static uint8_t pc_bit[N_PORTS][8];
static uint8_t pc_emulated[N_PORTS]; /* the port's pins whose changes the rig raises */
static avr_int_vector_t pc_vector[3];
static int pc_vector_on[3];
static joint_t joints[MAX_JOINTS];
static int n_joints;
static int lockstep;
static uint32_t edge_cycles = 64;
static int waiting;
static uint64_t exchanges;
static uint64_t window; /* cycles until the next tick, set at each tick end */
static avr_irq_t *adc_irq;
/* Encoder inputs are declared externally driven (AVR_IOCTL_IOPORT_SET_EXTERNAL): simavr
 * re-applies a port's pull-ups to its input pins on every write to PORTx or DDRx, which
 * would pull an input the rig holds low back to 1. With the pin in the port's external
 * mask it re-applies the external value instead, the phase the rig drives. Per port A..L. */
static uint8_t ext_mask[N_PORTS], ext_value[N_PORTS];
/* Memory watched at each tick start and reported in the io event ("mem"). */
static struct {
    uint16_t addr, len;
} watches[MAX_WATCH];
static int n_watches;
static uint8_t watch_bytes[MAX_WATCH_BYTES];
static int watch_total;
/* Digital inputs driven from outside (--input), e.g. limit switches: declared externally
 * driven like the encoder inputs; their level changes only when the host says so. */
static struct {
    char port;
    uint8_t bit, level;
    avr_irq_t *irq;
} inputs[MAX_INPUTS];
static int n_inputs;

/* PORTx data address of port A..L (PINx = PORTx - 2, DDRx = PORTx - 1); 0 if none. */
uint16_t pins_port_addr(char port)
{
    static const uint16_t addr[N_PORTS] = {0x22, 0x25, 0x28, 0x2B, 0x2E, 0x31,
                                           0x34, 0x102, 0,   0x105, 0x108, 0x10B};
    return port >= 'A' && port <= 'L' ? addr[port - 'A'] : 0;
}
#define port_addr pins_port_addr

static int parse_pin(const char *s, char *port, uint8_t *bit)
{
    if (strlen(s) < 2 || port_addr(s[0]) == 0 || s[1] < '0' || s[1] > '7') {
        return -1;
    }
    *port = s[0];
    *bit = (uint8_t)(s[1] - '0');
    return 0;
}

/* pwm=OCnX[:Pb] (timer n, channel X, the output pin the board file names); 0 on success.
 * The registers are resolved at init from simavr's model of the chip (pwm_resolve). */
static int parse_pwm(const char *val, joint_t *j)
{
    if (strlen(val) < 4 || strncmp(val, "OC", 2) || val[2] < '0' || val[2] > '9' ||
        val[3] < 'A' || val[3] > 'C' || (val[4] != 0 && val[4] != ':')) {
        return -1;
    }
    j->timer = val[2] - '0';
    j->channel = val[3] - 'A';
    j->pwm_port = 0;
    if (val[4] == ':') {
        char port;
        uint8_t bit;
        if (parse_pin(val + 5, &port, &bit) || val[7] != 0) {
            return -1;
        }
        j->pwm_port = port;
        j->pwm_bit = bit;
    }
    j->has_pwm = 1;
    return 0;
}


static int parse_joint(const char *spec)
{
    char buf[256], *tok, *save = NULL;
    joint_t *j;
    if (n_joints == MAX_JOINTS || strlen(spec) >= sizeof buf) {
        fprintf(stderr, "rig: at most %d joints\n", MAX_JOINTS);
        return -1;
    }
    j = &joints[n_joints];
    memset(j, 0, sizeof *j);
    j->pot = -1;
    j->pot_raw = 512;
    strcpy(buf, spec);
    for (tok = strtok_r(buf, ",", &save); tok; tok = strtok_r(NULL, ",", &save)) {
        char *eq = strchr(tok, '=');
        const char *key = tok, *val;
        if (eq == NULL) {
            goto bad;
        }
        *eq = 0;
        val = eq + 1;
        if (!strcmp(key, "pwm")) {
            if (parse_pwm(val, j)) {
                goto bad;
            }
        } else if (!strcmp(key, "dir")) {
            if (parse_pin(val, &j->dir_port, &j->dir_bit)) {
                goto bad;
            }
        } else if (!strcmp(key, "enc")) {
            if (strlen(val) != 5 || val[2] != ':' || parse_pin(val, &j->a_port, &j->a_bit) ||
                parse_pin(val + 3, &j->b_port, &j->b_bit)) {
                goto bad;
            }
            j->has_enc = 1;
        } else if (!strcmp(key, "pot")) {
            j->pot = atoi(val);
            if (j->pot < 0 || j->pot > 15) {
                goto bad;
            }
        } else if (!strcmp(key, "raw")) {
            j->pot_raw = atoi(val);
            if (j->pot_raw < 0 || j->pot_raw > 1023) {
                goto bad;
            }
        } else {
            goto bad;
        }
    }
    if (j->has_pwm != (j->dir_port != 0) || j->has_enc == (j->pot >= 0)) {
        goto bad;
    }
    n_joints++;
    return 0;
bad:
    fprintf(stderr, "rig: bad --joint %s (pwm=OCnX[:Pb],dir=Pb,enc=Pa:Pb | pot=CH[,raw=V])\n",
            spec);
    return -1;
}

/* PIN or PIN=LEVEL (LEVEL 0 or 1); 0 on success. */
static int parse_level(const char *s, char *port, uint8_t *bit, uint8_t *level, int need_level)
{
    if (parse_pin(s, port, bit)) {
        return -1;
    }
    if (s[2] == 0 && !need_level) {
        return 0;
    }
    if (s[2] != '=' || (s[3] != '0' && s[3] != '1') || s[4] != 0) {
        return -1;
    }
    *level = (uint8_t)(s[3] - '0');
    return 0;
}

static int find_input(char port, uint8_t bit)
{
    int i;
    for (i = 0; i < n_inputs; i++) {
        if (inputs[i].port == port && inputs[i].bit == bit) {
            return i;
        }
    }
    return -1;
}

int plant_option(const char *arg, const char *value, int *index)
{
    if (!strcmp(arg, "--input") && value) {
        char port;
        uint8_t bit, level = 0;
        if (n_inputs == MAX_INPUTS || parse_level(value, &port, &bit, &level, 0) ||
            find_input(port, bit) >= 0) {
            fprintf(stderr, "rig: bad --input %s (PIN or PIN=0|1, pins as port letter + bit, "
                            "each once, at most %d)\n", value, MAX_INPUTS);
            exit(2);
        }
        inputs[n_inputs].port = port;
        inputs[n_inputs].bit = bit;
        inputs[n_inputs].level = level;
        n_inputs++;
        (*index)++;
        return 1;
    }
    if (!strcmp(arg, "--joint") && value) {
        if (parse_joint(value)) {
            exit(2);
        }
        (*index)++;
        return 1;
    }
    if (!strcmp(arg, "--pcint") && value) {
        char port;
        uint8_t bit;
        if (parse_pin(value, &port, &bit) || value[2] != '=' || value[3] < '0' ||
            value[3] > '2' || value[4] != ':' || value[5] < '0' || value[5] > '7' || value[6]) {
            fprintf(stderr, "rig: bad --pcint %s (PIN=GROUP:BIT, e.g. K0=2:0)\n", value);
            exit(2);
        }
        pc_group[port_index(port)][bit] = (uint8_t)(value[3] - '0' + 1);
        pc_bit[port_index(port)][bit] = (uint8_t)(value[5] - '0');
        (*index)++;
        return 1;
    }
    if (!strcmp(arg, "--lockstep")) {
        lockstep = 1;
        return 1;
    }
    if (!strcmp(arg, "--watch") && value) {
        char *colon;
        unsigned long a = strtoul(value, &colon, 0), n = 1;
        if (*colon == ':') {
            n = strtoul(colon + 1, NULL, 0);
        }
        if (n_watches == MAX_WATCH || n < 1 || watch_total + (int)n > MAX_WATCH_BYTES ||
            a + n > 0x2200) {
            fprintf(stderr, "rig: bad --watch %s (ADDR[:LEN], at most %d bytes in all)\n",
                    value, MAX_WATCH_BYTES);
            exit(2);
        }
        watches[n_watches].addr = (uint16_t)a;
        watches[n_watches].len = (uint16_t)n;
        n_watches++;
        watch_total += (int)n;
        (*index)++;
        return 1;
    }
    if (!strcmp(arg, "--edge-cycles") && value) {
        edge_cycles = (uint32_t)strtoul(value, NULL, 10);
        if (edge_cycles < 1) {
            edge_cycles = 1;
        }
        (*index)++;
        return 1;
    }
    return 0;
}

int plant_joints(void)
{
    return n_joints;
}

int plant_inputs(void)
{
    return n_inputs;
}

int plant_uses_adc(int channel)
{
    int i;
    for (i = 0; i < n_joints; i++) {
        if (joints[i].pot == channel) {
            return 1;
        }
    }
    return 0;
}

static const uint8_t phase_ab[4] = {0x0, 0x2, 0x3, 0x1}; /* (A << 1) | B */


int pins_claim_input(char port, uint8_t bit)
{
    int p;
    if (port_addr(port) == 0 || bit > 7) {
        return -1;
    }
    p = port_index(port);
    if (ext_mask[p] & (1u << bit)) {
        return -1;
    }
    ext_mask[p] |= (uint8_t)(1u << bit);
    return 0;
}

void pins_drive_input(avr_t *avr, char port, uint8_t bit, uint8_t level)
{
    int p = port_index(port);
    avr_ioport_external_t e;
    if ((pc_emulated[p] & (1u << bit)) && ((ext_value[p] >> bit) & 1u) != level) {
        int g = pc_group[p][bit] - 1;
        if (avr->data[ADDR_PCMSK0 + g] & (1u << pc_bit[p][bit])) {
            avr_raise_interrupt(avr, &pc_vector[g]);
        }
    }
    if (level) {
        ext_value[p] |= (uint8_t)(1u << bit);
    } else {
        ext_value[p] &= (uint8_t)~(1u << bit);
    }
    e.name = (unsigned)port;
    e.mask = ext_mask[p];
    e.value = ext_value[p];
    avr_ioctl(avr, AVR_IOCTL_IOPORT_SET_EXTERNAL(port), &e);
}

/* Drive the current phase: the external value first (so a PORT write in between
 * re-applies the new level), then the pin IRQ (the PIN bit and the pin-change interrupt). */
static void drive_phase(joint_t *j)
{
    uint8_t ab = phase_ab[j->phase];
    pins_drive_input(j->avr, j->a_port, j->a_bit, (ab >> 1) & 1u);
    pins_drive_input(j->avr, j->b_port, j->b_bit, ab & 1u);
    avr_raise_irq(j->a_irq, (ab >> 1) & 1u);
    avr_raise_irq(j->b_irq, ab & 1u);
}

/* After a reset the PIN registers are cleared while the IRQs keep their last value (a
 * raise to the same value is filtered): write the phase into the PIN bits directly. */
static void restore_pin_bits(joint_t *j)
{
    uint8_t ab = phase_ab[j->phase];
    uint8_t *pa = &j->avr->data[port_addr(j->a_port) - 2u];
    uint8_t *pb = &j->avr->data[port_addr(j->b_port) - 2u];
    *pa = (uint8_t)((*pa & ~(1u << j->a_bit)) | (((ab >> 1) & 1u) << j->a_bit));
    *pb = (uint8_t)((*pb & ~(1u << j->b_bit)) | ((ab & 1u) << j->b_bit));
}

/* An --input at its level: the external value first, then the pin IRQ (the PIN bit and
 * the pin-change interrupt). */
static void drive_input(avr_t *avr, int i)
{
    pins_drive_input(avr, inputs[i].port, inputs[i].bit, inputs[i].level);
    avr_raise_irq(inputs[i].irq, inputs[i].level);
}

/* After a reset, as restore_pin_bits. */
static void restore_input_bit(avr_t *avr, int i)
{
    uint8_t *pin = &avr->data[port_addr(inputs[i].port) - 2u];
    uint8_t m = (uint8_t)(1u << inputs[i].bit);
    *pin = (uint8_t)(inputs[i].level ? (*pin | m) : (*pin & ~m));
}

/* One edge toward the target; one input changes per edge, as on a real encoder. */
static avr_cycle_count_t edge_timer(avr_t *avr, avr_cycle_count_t when, void *param)
{
    joint_t *j = (joint_t *)param;
    (void)avr;
    if (j->count == j->target) {
        j->timer_on = 0;
        return 0;
    }
    if (j->target > j->count) {
        j->phase = (uint8_t)((j->phase + 1u) & 3u);
        j->count++;
    } else {
        j->phase = (uint8_t)((j->phase + 3u) & 3u);
        j->count--;
    }
    drive_phase(j);
    if (j->count == j->target) {
        j->timer_on = 0;
        return 0;
    }
    return when + j->spacing;
}

static void set_target(avr_t *avr, joint_t *j, int32_t target)
{
    uint64_t d;
    j->target = target;
    d = (uint64_t)llabs((long long)target - j->count);
    if (d == 0) {
        return;
    }
    /* finish the edges by 90% of the time to the next tick, no closer than edge_cycles */
    j->spacing = window && d ? (uint32_t)(window * 9 / 10 / d) : edge_cycles;
    if (j->spacing < edge_cycles) {
        j->spacing = edge_cycles;
    }
    if (j->timer_on) {
        avr_cycle_timer_cancel(avr, edge_timer, j);
    }
    j->timer_on = 1;
    avr_cycle_timer_register(avr, 1, edge_timer, j);
}

static void set_pot(joint_t *j, int32_t raw)
{
    uint32_t mv;
    if (raw < 0) {
        raw = 0;
    }
    if (raw > 1023) {
        raw = 1023;
    }
    /* simavr converts mV * 1023 / AVcc (truncated): the smallest mV giving raw */
    j->pot_raw = raw;
    mv = ((uint32_t)raw * VCC_MV + 1022u) / 1023u;
    avr_raise_irq(adc_irq + ADC_IRQ_ADC0 + j->pot, mv);
}

static int port_exists(avr_t *avr, char port)
{
    return avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port), 0) != NULL;
}

static char port_of_addr(uint16_t port_reg)
{
    char p;
    for (p = 'A'; p <= 'L'; p++) {
        if (pins_port_addr(p) != 0 && pins_port_addr(p) == port_reg) {
            return p;
        }
    }
    return 0;
}

/* The PWM channel's registers and output pin from simavr's model of this chip (its timer
 * module: OCRnX's low byte, the COMnX bits in TCCRnA, the clock-select register, the OCnX
 * pin), so one joint spec works on every chip simavr models; the firmware runs each PWM
 * timer in an 8-bit mode, so the low byte is the duty. A pin given in the spec must be the
 * chip's OCnX pin (the board file and the chip agree). 0 on success. */
static int pwm_resolve(avr_t *avr, joint_t *j, int index)
{
    avr_io_t *io;
    avr_timer_comp_t *comp;
    char pin_port;
    for (io = avr->io_port; io; io = io->next) {
        if (io->irq_ioctl_get == (uint32_t)AVR_IOCTL_TIMER_GETIRQ('0' + j->timer)) {
            break;
        }
    }
    if (io == NULL) {
        fprintf(stderr, "rig: joint %d: this chip has no Timer%d\n", index, j->timer);
        return -1;
    }
    comp = &((avr_timer_t *)io)->comp[j->channel];
    if (comp->r_ocr == 0 || comp->com.reg == 0) {
        fprintf(stderr, "rig: joint %d: Timer%d has no channel %c\n", index, j->timer,
                'A' + j->channel);
        return -1;
    }
    j->ocr = comp->r_ocr;
    j->tccra = comp->com.reg;
    j->com_shift = comp->com.bit;
    j->tccrb = ((avr_timer_t *)io)->cs[0].reg;
    pin_port = port_of_addr(comp->com_pin.reg);
    if (j->pwm_port && pin_port && (j->pwm_port != pin_port || j->pwm_bit != comp->com_pin.bit)) {
        fprintf(stderr, "rig: joint %d: OC%d%c is pin %c%u on this chip, not %c%u\n", index,
                j->timer, 'A' + j->channel, pin_port, comp->com_pin.bit, j->pwm_port,
                j->pwm_bit);
        return -1;
    }
    if (!j->pwm_port && pin_port) {
        j->pwm_port = pin_port;
        j->pwm_bit = comp->com_pin.bit;
    }
    return 0;
}

/* Which --pcint pins the rig must raise itself: those on ports whose simavr model has
 * no pin-change vector; their groups' vectors registered (once). */
static int pcint_init(avr_t *avr)
{
    avr_io_t *io;
    int p, b;
    for (p = 0; p < N_PORTS; p++) {
        avr_ioport_t *port = NULL;
        for (io = avr->io_port; io; io = io->next) {
            if (io->irq_ioctl_get == (uint32_t)AVR_IOCTL_IOPORT_GETIRQ('A' + p)) {
                port = (avr_ioport_t *)io;
            }
        }
        for (b = 0; b < 8; b++) {
            int g = pc_group[p][b] - 1;
            if (g < 0 || port == NULL || port->pcint.vector != 0) {
                continue;
            }
            pc_emulated[p] |= (uint8_t)(1u << b);
            if (!pc_vector_on[g]) {
                pc_vector[g].enable = (avr_regbit_t)AVR_IO_REGBIT(ADDR_PCICR, g);
                pc_vector[g].raised = (avr_regbit_t)AVR_IO_REGBIT(ADDR_PCIFR, g);
                pc_vector[g].vector = (uint8_t)(pins_pcint_vector0 + g);
                avr_register_vector(avr, &pc_vector[g]);
                pc_vector_on[g] = 1;
            }
        }
    }
    return 0;
}

int plant_init(avr_t *avr)
{
    int i;
    pcint_init(avr);
    avr->vcc = avr->avcc = avr->aref = VCC_MV;
    adc_irq = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, 0);
    for (i = 0; i < n_watches; i++) {
        if (watches[i].addr + watches[i].len > avr->ramend + 1u) {
            fprintf(stderr, "rig: --watch 0x%x:%u is beyond the RAM (ends at 0x%x)\n",
                    watches[i].addr, watches[i].len, avr->ramend);
            return -1;
        }
    }
    for (i = 0; i < n_joints; i++) {
        joint_t *j = &joints[i];
        j->avr = avr;
        if (j->has_pwm && pwm_resolve(avr, j, i) != 0) {
            return -1;
        }
        if (j->has_pwm && !port_exists(avr, j->dir_port)) {
            fprintf(stderr, "rig: joint %d: this chip has no port %c\n", i, j->dir_port);
            return -1;
        }
        if (j->has_enc) {
            j->a_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(j->a_port), j->a_bit);
            j->b_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(j->b_port), j->b_bit);
            if (j->a_irq == NULL || j->b_irq == NULL) {
                fprintf(stderr, "rig: no IRQ for the encoder pins of joint %d\n", i);
                return -1;
            }
            if (pins_claim_input(j->a_port, j->a_bit) || pins_claim_input(j->b_port, j->b_bit)) {
                fprintf(stderr, "rig: the encoder pins of joint %d are driven twice\n", i);
                return -1;
            }
        } else if (adc_irq == NULL || j->pot >= pins_adc_channels) {
            fprintf(stderr, "rig: joint %d: this chip has no ADC channel %d\n", i, j->pot);
            return -1;
        }
    }
    for (i = 0; i < n_inputs; i++) {
        char port = inputs[i].port;
        uint8_t bit = inputs[i].bit;
        int k;
        for (k = 0; k < n_joints; k++) {
            joint_t *j = &joints[k];
            if ((j->has_pwm && j->dir_port == port && j->dir_bit == bit) ||
                (j->has_pwm && j->pwm_port && j->pwm_port == port && j->pwm_bit == bit)) {
                fprintf(stderr, "rig: --input %c%u is an output of joint %d\n", port, bit, k);
                return -1;
            }
        }
        inputs[i].irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port), bit);
        if (inputs[i].irq == NULL || pins_claim_input(port, bit)) {
            fprintf(stderr, "rig: --input %c%u: the pin is already driven\n", port, bit);
            return -1;
        }
    }
    plant_reset(avr);
    return 0;
}

/* After a reset the encoders keep their count, the potentiometers their value and the
 * inputs their level (the arm did not move); the pins are driven again. */
void plant_reset(avr_t *avr)
{
    int i;
    waiting = 0;
    for (i = 0; i < n_inputs; i++) {
        drive_input(avr, i);
        restore_input_bit(avr, i);
    }
    for (i = 0; i < n_joints; i++) {
        joint_t *j = &joints[i];
        j->timer_on = 0; /* avr_reset dropped every cycle timer */
        j->target = j->count;
        if (j->has_enc) {
            drive_phase(j);
            restore_pin_bits(j);
        } else {
            set_pot(j, j->pot_raw);
        }
    }
}

void plant_set_next_tick(uint64_t cycles_left)
{
    window = cycles_left;
}

void plant_tick_start(avr_t *avr, uint64_t t)
{
    int w, o = 0;
    (void)t;
    for (w = 0; w < n_watches; w++) {
        memcpy(watch_bytes + o, avr->data + watches[w].addr, watches[w].len);
        o += watches[w].len;
    }
}

void plant_tick_end(avr_t *avr, uint64_t t)
{
    (void)avr;
    (void)t;
    if (lockstep && (n_joints > 0 || n_inputs > 0)) {
        waiting = 1;
    }
}

int plant_waiting(void)
{
    return waiting;
}

void plant_emit_io(avr_t *avr, uint64_t t, char *buf, int size)
{
    int i, n;
    char ocr[96] = "", dir[48] = "", on[64] = "", duty[96] = "", mem[4 * MAX_WATCH_BYTES + 2] = "";
    for (i = 0; i < n_joints; i++) {
        joint_t *j = &joints[i];
        int o = 0, d = 0, active = 0, signed_duty;
        const char *sep = i ? "," : "";
        if (j->has_pwm) {
            uint8_t com = (uint8_t)((avr->data[j->tccra] >> j->com_shift) & 3u);
            o = avr->data[j->ocr];
            active = (com == 2u || com == 3u) && (avr->data[j->tccrb] & 7u) != 0;
            if (com == 3u) {
                o = 255 - o; /* inverting output */
            }
            d = (avr->data[port_addr(j->dir_port)] >> j->dir_bit) & 1;
        }
        signed_duty = active ? (d ? o : -o) : 0;
        snprintf(ocr + strlen(ocr), sizeof ocr - strlen(ocr), "%s%d", sep, o);
        snprintf(dir + strlen(dir), sizeof dir - strlen(dir), "%s%d", sep, d);
        snprintf(on + strlen(on), sizeof on - strlen(on), "%s%s", sep, active ? "true" : "false");
        snprintf(duty + strlen(duty), sizeof duty - strlen(duty), "%s%d", sep, signed_duty);
    }
    for (i = 0; i < watch_total; i++) {
        snprintf(mem + strlen(mem), sizeof mem - strlen(mem), "%s%u", i ? "," : "",
                 watch_bytes[i]);
    }
    n = snprintf(buf, (size_t)size,
                 "{\"event\":\"io\",\"n\":%llu,\"cycle\":%llu,\"window\":%llu,\"ocr\":[%s],"
                 "\"dir\":[%s],\"on\":[%s],\"duty\":[%s],\"mem\":[%s]}",
                 (unsigned long long)exchanges, (unsigned long long)t,
                 (unsigned long long)window, ocr, dir, on, duty, mem);
    (void)n;
    exchanges++;
}

/* "PIN=L PIN=L ...": each a declared --input; the levels apply at once. 0, or -1 if a
 * token is not one (the others still apply). */
static int set_levels(avr_t *avr, const char *p)
{
    int bad = 0;
    for (;;) {
        char tok[16], port;
        uint8_t bit, level;
        size_t len;
        int i;
        p += strspn(p, " \t");
        len = strcspn(p, " \t");
        if (len == 0) {
            return bad ? -1 : 0;
        }
        if (len >= sizeof tok) {
            bad = 1;
            p += len;
            continue;
        }
        memcpy(tok, p, len);
        tok[len] = 0;
        p += len;
        if (parse_level(tok, &port, &bit, &level, 1) || (i = find_input(port, bit)) < 0) {
            bad = 1;
            continue;
        }
        if (inputs[i].level != level) {
            inputs[i].level = level;
            drive_input(avr, i);
        }
    }
}

int plant_command(avr_t *avr, const char *cmd, const char *arg)
{
    const char *p = arg ? arg : "";
    if (!strcmp(cmd, "sensors")) {
        int i;
        for (i = 0; i < n_joints; i++) {
            char *end;
            long v = strtol(p, &end, 10);
            if (end == p) {
                break;
            }
            p = end;
            if (joints[i].has_enc) {
                set_target(avr, &joints[i], (int32_t)v);
            } else {
                set_pot(&joints[i], (int32_t)v);
            }
        }
        waiting = 0;
        return set_levels(avr, p) ? 2 : 1;
    }
    if (!strcmp(cmd, "pins")) {
        return set_levels(avr, p) ? 2 : 1;
    }
    return 0;
}
