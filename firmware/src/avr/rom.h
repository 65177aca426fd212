/* AVR port of board_rom.h: tables in program memory, read with lpm. */
#ifndef ARMLOOP_AVR_ROM_H
#define ARMLOOP_AVR_ROM_H

#include <avr/pgmspace.h>

#define BOARD_ROM PROGMEM
#define board_rom_read_u8(p) pgm_read_byte(p)
#define board_rom_read_u16(p) pgm_read_word(p)
#define board_rom_read_u32(p) pgm_read_dword(p)
#define board_rom_copy(dst, src, n) memcpy_P((dst), (src), (n))

#endif
