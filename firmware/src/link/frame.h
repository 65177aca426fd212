/* Link frames (docs/protocol.md section 1): COBS(header | payload | crc16) 0x00.
 *
 * Decoded frame: type u8, flags u8, seq u16 (LE), payload 0..58 bytes, CRC-16/CCITT-FALSE
 * of header and payload (LE). At most 64 decoded bytes, 65 encoded, 66 on the wire.
 *
 * The decoder is fed one byte at a time (from the UART receive path) and needs no
 * buffer besides its own 64 bytes. Every 0x00 ends one candidate and counts exactly
 * one outcome, so delimiters == the sum of counts[] at all times. Static, no malloc,
 * no float. */
#ifndef ARMLOOP_LINK_FRAME_H
#define ARMLOOP_LINK_FRAME_H

#include <stddef.h>
#include <stdint.h>

/* Sizes (LINK_HEADER_SIZE, LINK_MAX_FRAME, ...), LINK_FLAG_RETX and the outcome codes. */
#include "armloop_protocol.h"

/* Outcomes of one candidate (the table's Outcome codes). */
typedef enum {
    LINK_OK = LINK_OUTCOME_OK,
    LINK_EMPTY = LINK_OUTCOME_EMPTY,
    LINK_TOO_LONG = LINK_OUTCOME_TOO_LONG,
    LINK_BAD_COBS = LINK_OUTCOME_BAD_COBS,
    LINK_TOO_SHORT = LINK_OUTCOME_TOO_SHORT,
    LINK_BAD_CRC = LINK_OUTCOME_BAD_CRC,
    LINK_OUTCOMES = LINK_OUTCOME_COUNT,
    LINK_PENDING = 0xFF /* no delimiter yet */
} link_outcome_t;

typedef struct {
    uint8_t buf[LINK_MAX_FRAME]; /* decoded bytes of the candidate in progress */
    uint8_t len;                 /* decoded bytes so far */
    uint8_t enc_len;             /* encoded bytes so far (stops counting past the limit) */
    uint8_t code;                /* COBS code of the current group */
    uint8_t left;                /* data bytes still due in the current group */
    uint8_t overflow;            /* candidate too long: discard up to the next 0x00 */
    uint8_t frame_len;           /* decoded length of the last good frame, CRC included */
    uint32_t delimiters;
    uint32_t counts[LINK_OUTCOMES];
} link_decoder_t;

typedef struct {
    uint8_t type;
    uint8_t flags;
    uint16_t seq;
    const uint8_t *payload; /* points into the decoder's buffer */
    uint8_t payload_len;
} link_frame_t;

void link_decoder_init(link_decoder_t *d);

/* Feed one received byte. Returns LINK_PENDING, or the outcome of the candidate the
 * byte (a 0x00) ended. After LINK_OK, link_decoder_frame() describes the frame until
 * the next byte is fed. */
link_outcome_t link_decoder_feed(link_decoder_t *d, uint8_t byte);

/* The last good frame. Only valid right after link_decoder_feed() returned LINK_OK. */
void link_decoder_frame(const link_decoder_t *d, link_frame_t *f);

/* Encode a frame into out (capacity cap, LINK_MAX_WIRE is always enough), delimiter
 * included. Returns the wire length, or 0 if the payload is longer than
 * LINK_MAX_PAYLOAD or out is too small. */
size_t link_frame_encode(uint8_t type, uint8_t flags, uint16_t seq, const uint8_t *payload,
                         size_t payload_len, uint8_t *out, size_t cap);

#endif
