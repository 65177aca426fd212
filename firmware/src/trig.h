/* Sine and cosine of a uint16 binary angle (65536 per turn), Q15 results.
 * 257-entry table with linear interpolation; reference: codegen/trig.py. */
#ifndef ARMLOOP_TRIG_H
#define ARMLOOP_TRIG_H

#include <stdint.h>

#define TRIG_TABLE_ENTRIES 257

int16_t trig_sin_q15(uint16_t angle);
int16_t trig_cos_q15(uint16_t angle);

#endif
