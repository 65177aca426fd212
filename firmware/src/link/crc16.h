/* CRC-16/CCITT-FALSE: polynomial 0x1021, init 0xFFFF, not reflected, no final XOR.
 * Check value over "123456789": 0x29B1. Same as host/link/crc.py.
 *
 * Computed without a table (a 512-byte table would cost a quarter of the Uno's RAM
 * unless kept in flash): the byte-wise shift-and-xor form of the polynomial. */
#ifndef ARMLOOP_LINK_CRC16_H
#define ARMLOOP_LINK_CRC16_H

#include <stddef.h>
#include <stdint.h>

#define CRC16_INIT 0xFFFFu

/* Continue a CRC with one byte. */
uint16_t crc16_update(uint16_t crc, uint8_t byte);

/* CRC of n bytes, starting from CRC16_INIT. */
uint16_t crc16(const uint8_t *data, size_t n);

#endif
