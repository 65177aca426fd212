/* Constant tables in flash, for generic code (see board.h):
 *
 *   static const T name[] BOARD_ROM = ...;   a table in flash
 *   board_rom_read_u8(p), _u16(p), _u32(p)   one byte / 16-bit / 32-bit word at p
 *   board_rom_copy(dst, src, n)              n bytes from flash to RAM
 *
 * Macros, so a read is the port's single instruction (lpm on the AVR). */
#ifndef ARMLOOP_BOARD_ROM_H
#define ARMLOOP_BOARD_ROM_H

#if defined(__AVR__)
#include "avr/rom.h"
#else
#include "native/rom.h"
#endif

#endif
