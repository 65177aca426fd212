/* Native stand-in for <avr/pgmspace.h>: flash is ordinary memory. */
#ifndef ARMLOOP_NATIVE_AVR_PGMSPACE_H
#define ARMLOOP_NATIVE_AVR_PGMSPACE_H

#include <stdint.h>
#include <string.h>

#define PROGMEM
#define PSTR(s) (s)
#define pgm_read_byte(p) (*(const uint8_t *)(p))
#define memcpy_P(dst, src, n) memcpy((dst), (src), (n))

#endif
