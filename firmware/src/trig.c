/* Table sine: the table lives in the board's flash (board_rom.h). */
#include "trig.h"

#include "board_rom.h"

#define TRIG_TABLE_ATTR BOARD_ROM
#define TRIG_READ(i) ((int16_t)board_rom_read_u16(&trig_sine_table[(i)]))

#include "trig_table.inc"

int16_t trig_sin_q15(uint16_t angle)
{
    /* Nodes sit at (i + 1/2) table steps: remove the half step (128), wrapping. */
    uint16_t a = (uint16_t)(angle - 128u);
    uint8_t i = (uint8_t)(a >> 8);
    uint8_t f = (uint8_t)a;
    int16_t y0 = TRIG_READ(i);
    int16_t dy = (int16_t)(TRIG_READ(i + 1) - y0);
    /* |dy| <= 805, so dy * f + 128 fits 20 bits; >> 8 is a byte move. */
    return (int16_t)(y0 + (int16_t)(((int32_t)dy * f + 128) >> 8));
}

int16_t trig_cos_q15(uint16_t angle)
{
    return trig_sin_q15((uint16_t)(angle + 0x4000u));
}
