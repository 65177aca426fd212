/* The arm at the pins of the emulated board: the rig reads each joint's actuator
 * outputs (8-bit PWM compare register and its timer's mode, direction pin) and drives
 * its sensor inputs (quadrature A/B edges through the IO port IRQs, or an ADC
 * channel for a potentiometer).
 *
 * Options (rig command line):
 *   --joint pwm=OC0B,dir=D7,enc=D2:D4    one per joint, in joint order; enc=PA:PB;
 *                                        pwm=OCnX[:Pb] any 8-bit-mode PWM channel of
 *                                        timers 0-5 the chip has (:Pb its output pin)
 *   --joint pwm=OC0A,dir=B0,pot=3,raw=600 (pins as port letter + bit) or pot=ADC channel,
 *                                        raw= its value at power-up (default 512)
 *   --lockstep                           exchange with the plant after every tick
 *   --edge-cycles N                      shortest time between two encoder edges (64)
 *   --watch ADDR[:LEN]                   data-space bytes copied at every tick start and
 *                                        reported in the io event as "mem" (repeatable)
 *   --pcint PIN=G:B                      the pin's pin-change interrupt (group G = PCINTG
 *                                        vector and PCMSKG, bit B), from the board file;
 *                                        used where simavr models none (the ATmega2560's
 *                                        ports E0, J, K): the rig raises the vector itself
 *   --input B0[=L]                       a digital input driven from outside (a limit
 *                                        switch), level L (0 or 1, default 0) from
 *                                        power-up; pins as port letter + bit (repeatable)
 *
 * Encoder inputs and --input pins are declared externally driven
 * (AVR_IOCTL_IOPORT_SET_EXTERNAL, value = the phase or the level, updated at every change),
 * so the firmware's writes to a port with such inputs on it (pull-ups, a direction pin)
 * never disturb them, and the firmware reads phase 00 (count 0) and each input's power-up
 * level from power-up. Inputs keep their level across a reset of the chip.
 *
 * Lockstep: when the tick span closes, the rig stops the chip, emits
 *   {"event":"io","n":K,"cycle":C,"ocr":[..],"dir":[..],"on":[..],"duty":[..],"mem":[..]}
 * and waits on stdin for the sensor values at the end of the coming period:
 *   sensors V0 V1 ... [B0=L ...]   counts for encoder joints, raw ADC 0..1023 for pot
 *                                  joints, then levels of --input pins
 *   pins B0=L ...                  levels of --input pins only (the chip stays stopped)
 * Encoder edges toward the new counts are spread over the time left before the next
 * tick (at least --edge-cycles apart; what does not fit carries on into the next
 * period). Input levels change at once, before the chip resumes: the firmware reads them
 * from the next tick's start on (and in its main loop before it). Lockstep waits with
 * --input pins alone too (no joints). Outside lockstep "sensors" sets targets and "pins"
 * levels at any time. */
#ifndef ARMLOOP_RIG_PLANT_PINS_H
#define ARMLOOP_RIG_PLANT_PINS_H

#include <stdint.h>

#include "sim_avr.h"

int plant_option(const char *arg, const char *value, int *index);
int plant_init(avr_t *avr);
void plant_reset(avr_t *avr);
int plant_joints(void);
int plant_inputs(void);
/* The tick span opened at cycle t (called from inside the core): snapshot the watches. */
void plant_tick_start(avr_t *avr, uint64_t t);
/* The tick span closed at cycle t (called from inside the core). */
void plant_tick_end(avr_t *avr, uint64_t t);
/* An exchange is due: the rig emits the io event and waits for "sensors". */
int plant_waiting(void);
void plant_emit_io(avr_t *avr, uint64_t t, char *buf, int size);
/* A command for the plant; returns 1 if it was one, 2 if it was one with a bad argument
 * (a pin level that is not PIN=0|1 of a declared --input; the rest applied). */
int plant_command(avr_t *avr, const char *cmd, const char *arg);
/* Cycle of the next tick start as the rig expects it, for spreading edges. */
void plant_set_next_tick(uint64_t cycle);
/* A potentiometer joint reads ADC channel `channel`. */
int plant_uses_adc(int channel);

/* Inputs driven from outside the chip (encoder joints, the scripted stimulus of
 * stimulus.h). Claim a pin once (0, or -1 if it is taken or no pin): it joins its port's
 * externally driven mask. Drive sets its level in that declaration (raise the pin's IRQ
 * after it, for the PIN bit and the pin-change interrupt). */
int pins_claim_input(char port, uint8_t bit);
/* PORTx data address of port A..L (PINx = PORTx - 2); 0 for no such letter. */
uint16_t pins_port_addr(char port);
/* ADC channels of the chip (8 on the ATmega328P, 16 on the ATmega2560), set before init. */
extern int pins_adc_channels;
/* The vector number of PCINT0 (3 on the ATmega328P, 9 on the ATmega2560); PCINT1, 2 follow. */
extern int pins_pcint_vector0;
void pins_drive_input(avr_t *avr, char port, uint8_t bit, uint8_t level);

#endif
