/* Scripted stimulus at the pins, for tests that need an input held or a sequence of
 * edges without a plant in the loop, and data-space bytes read at the end of the run.
 *
 * Options (rig command line, each repeatable):
 *   --adc CH:MV                      analog input CH (0..15) held at MV millivolts;
 *                                    simavr converts MV x 1023 / AVcc, AVcc = 5000 mV
 *   --quad PORT:A:B:STEPS:PERIOD:AT  quadrature on PORT bits A and B (pins as PORT letter
 *                                    A..L and bit numbers): |STEPS| 4x steps,
 *                                    backwards when negative, one every PERIOD cycles,
 *                                    the first at cycle AT of emulated time; A leads B
 *                                    going forward (00 -> 10 -> 11 -> 01); both inputs
 *                                    rest high (11, an idle encoder on pull-ups) from
 *                                    power-up until the first step
 *   --peek ADDR                      the data-space byte at ADDR, reported at the end in
 *                                    the exit event: "peek":{"ADDR":VALUE,...}
 *
 * Quadrature inputs are declared externally driven (plant_pins.h), so the firmware's
 * pull-ups and port writes never disturb them; a pin is driven by one source only (a
 * --quad pin taken by an encoder joint or another --quad is a usage error, as is an
 * ADC channel of a potentiometer joint). The edges keep to emulated time across a
 * reset of the chip: the inputs are driven again at their current levels and the
 * remaining steps go on at their times, as a motor turning an encoder would. */
#ifndef ARMLOOP_RIG_STIMULUS_H
#define ARMLOOP_RIG_STIMULUS_H

#include <stdint.h>

#include "sim_avr.h"

/* Takes a stimulus option (and its value: *index advances); 1 if it was one. */
int stim_option(const char *arg, const char *value, int *index);
/* After plant_init: claims the pins. `clock` is the rig's emulated time in cycles,
 * continuous across resets. Returns 0, or -1 (message on stderr). */
int stim_init(avr_t *avr, uint64_t (*clock)(void));
/* After every reset of the chip, the power-on one included: drive the inputs and
 * (re)start the pending quadrature steps. */
void stim_reset(avr_t *avr);
/* The exit event's peek field ("\"peek\":{...},"), or "" without --peek. */
void stim_peek_json(avr_t *avr, char *buf, int size);

#endif
