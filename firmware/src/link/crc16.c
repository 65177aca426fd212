#include "crc16.h"

uint16_t crc16_update(uint16_t crc, uint8_t byte)
{
    /* Divide by x^16 + x^12 + x^5 + 1 one byte at a time: with t the top byte of the
     * CRC xored with the input, the remainder of t * x^16 is t ^ (t>>4) placed at
     * bits 0, 5 and 12. */
    crc = (uint16_t)((crc >> 8) | (crc << 8));
    crc ^= byte;
    crc ^= (uint16_t)((crc & 0xFFu) >> 4);
    crc ^= (uint16_t)(crc << 12);
    crc ^= (uint16_t)((crc & 0xFFu) << 5);
    return crc;
}

uint16_t crc16(const uint8_t *data, size_t n)
{
    uint16_t crc = CRC16_INIT;
    for (size_t i = 0; i < n; i++) {
        crc = crc16_update(crc, data[i]);
    }
    return crc;
}
