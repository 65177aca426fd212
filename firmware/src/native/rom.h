/* Native port of board_rom.h: flash is ordinary memory. */
#ifndef ARMLOOP_NATIVE_ROM_H
#define ARMLOOP_NATIVE_ROM_H

#include <stdint.h>
#include <string.h>

#define BOARD_ROM
#define board_rom_read_u8(p) (*(const uint8_t *)(p))
#define board_rom_read_u16(p) (*(const uint16_t *)(p))
#define board_rom_read_u32(p) (*(const uint32_t *)(p))
#define board_rom_copy(dst, src, n) memcpy((dst), (src), (n))

#endif
