/* Sensors: table-driven 4x quadrature decoding on pin-change interrupts, and a
 * round-robin ADC scan of the potentiometers. See hal.h. */
#include <avr/interrupt.h>
#include <avr/pgmspace.h>

#include "hal.h"

volatile uint8_t hal_encoder_errors;

#if RT_N_QUAD > 0
volatile int32_t hal_quad_count[RT_N_QUAD];
static uint8_t quad_state[RT_N_QUAD]; /* last (A << 1) | B, read only inside the PCINT ISRs */

#define QUAD_BAD 2
/* Index (old << 2) | new, states (A << 1) | B. Forward (A leads B) is
 * 00 -> 10 -> 11 -> 01 -> 00; both inputs changing is a missed edge. */
static const int8_t quad_table[16] PROGMEM = {
    0, -1, 1, QUAD_BAD,  1, 0, QUAD_BAD, -1,  -1, QUAD_BAD, 0, 1,  QUAD_BAD, 1, -1, 0,
};

static inline uint8_t quad_read(uint8_t port, uint8_t bit_a, uint8_t bit_b)
{
    return (uint8_t)((((port >> bit_a) & 1u) << 1) | ((port >> bit_b) & 1u));
}

static inline void quad_update(uint8_t q, uint8_t now)
{
    int8_t d = (int8_t)pgm_read_byte(&quad_table[(uint8_t)(quad_state[q] << 2) | now]);
    quad_state[q] = now;
    if (d == QUAD_BAD) {
        if (hal_encoder_errors != 0xFFu) {
            hal_encoder_errors++;
        }
    } else {
        hal_quad_count[q] += d;
    }
}

/* X(quadrature index, PINx, bit of A, bit of B), one per encoder of the group. */
#define QUAD_DECODE(q, PINREG, A, B) quad_update((q), quad_read((PINREG), (A), (B)));
#define QUAD_START(q, PINREG, A, B) quad_state[(q)] = quad_read((PINREG), (A), (B));

#if RT_PCICR_BITS & 0x01
ISR(PCINT0_vect)
{
    RT_PCINT0_DECODE(QUAD_DECODE)
}
#endif
#if RT_PCICR_BITS & 0x02
ISR(PCINT1_vect)
{
    RT_PCINT1_DECODE(QUAD_DECODE)
}
#endif
#if RT_PCICR_BITS & 0x04
ISR(PCINT2_vect)
{
    RT_PCINT2_DECODE(QUAD_DECODE)
}
#endif
#endif /* RT_N_QUAD */

#if RT_N_POT > 0
volatile uint16_t hal_pot_raw[RT_N_POT];
static const uint8_t pot_channel[RT_N_POT] = RT_POT_CHANNELS;
static uint8_t pot_current;
static volatile uint8_t pot_scanned;

static void adc_select(uint8_t ch)
{
    ADMUX = (uint8_t)(_BV(REFS0) | (ch & 0x07u)); /* AVcc reference */
#ifdef MUX5
    ADCSRB = (uint8_t)((ch & 0x08u) ? _BV(MUX5) : 0u);
#endif
}

/* One conversion done: store it, move to the next channel, start again. */
ISR(ADC_vect)
{
    hal_pot_raw[pot_current] = ADC;
    if (++pot_current == RT_N_POT) {
        pot_current = 0;
        pot_scanned = 1;
    }
    adc_select(pot_channel[pot_current]);
    ADCSRA = (uint8_t)(ADCSRA | _BV(ADSC));
}
#endif

uint8_t hal_sensors_ready(void)
{
#if RT_N_POT > 0
    return pot_scanned;
#else
    return 1;
#endif
}

void hal_encoder_init(void)
{
    RT_SENSOR_PINS_INIT();
#if RT_N_QUAD > 0
    RT_QUAD_ALL(QUAD_START)
#endif
#ifdef PCMSK0
    PCMSK0 = (uint8_t)(PCMSK0 | RT_PCMSK0_BITS);
#endif
#ifdef PCMSK1
    PCMSK1 = (uint8_t)(PCMSK1 | RT_PCMSK1_BITS);
#endif
#ifdef PCMSK2
    PCMSK2 = (uint8_t)(PCMSK2 | RT_PCMSK2_BITS);
#endif
    PCIFR = RT_PCICR_BITS; /* drop edges seen before the start state was read */
    PCICR = (uint8_t)(PCICR | RT_PCICR_BITS);
#if RT_N_POT > 0
    DIDR0 = RT_DIDR0_BITS;
#ifdef DIDR2
    DIDR2 = RT_DIDR2_BITS;
#endif
    pot_current = 0;
    adc_select(pot_channel[0]);
    /* ADC clock F_CPU/128 = 125 kHz: 104 us per conversion; interrupt on completion. */
    ADCSRA = (uint8_t)(_BV(ADEN) | _BV(ADIE) | _BV(ADSC) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0));
#endif
}
