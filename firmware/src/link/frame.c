#include "frame.h"

#include "cobs.h"
#include "crc16.h"

static void reset_candidate(link_decoder_t *d)
{
    d->len = 0;
    d->enc_len = 0;
    d->code = 0;
    d->left = 0;
    d->overflow = 0;
}

void link_decoder_init(link_decoder_t *d)
{
    reset_candidate(d);
    d->frame_len = 0;
    d->delimiters = 0;
    for (uint8_t i = 0; i < LINK_OUTCOMES; i++) {
        d->counts[i] = 0;
    }
}

static link_outcome_t finish(const link_decoder_t *d)
{
    if (d->overflow) return LINK_TOO_LONG;
    if (d->enc_len == 0) return LINK_EMPTY;
    if (d->left != 0) return LINK_BAD_COBS; /* the last group ran past the delimiter */
    if (d->len < LINK_MIN_FRAME) return LINK_TOO_SHORT;
    uint8_t body = (uint8_t)(d->len - LINK_CRC_SIZE);
    uint16_t want = (uint16_t)(d->buf[body] | ((uint16_t)d->buf[body + 1u] << 8));
    if (crc16(d->buf, body) != want) return LINK_BAD_CRC;
    return LINK_OK;
}

link_outcome_t link_decoder_feed(link_decoder_t *d, uint8_t byte)
{
    if (byte == 0) {
        link_outcome_t r = finish(d);
        if (r == LINK_OK) d->frame_len = d->len;
        d->delimiters++;
        d->counts[r]++;
        reset_candidate(d);
        return r;
    }
    if (d->overflow) return LINK_PENDING;
    if (d->enc_len >= LINK_MAX_ENCODED) {
        d->overflow = 1;
        return LINK_PENDING;
    }
    d->enc_len++;
    if (d->left == 0) {
        /* A code byte. The previous group (if any) ended with an implied zero unless
         * it was a full 0xFF group. */
        if (d->enc_len > 1u && d->code != 0xFFu) {
            d->buf[d->len++] = 0; /* len < enc_len - 1 <= LINK_MAX_FRAME: always fits */
        }
        d->code = byte;
        d->left = (uint8_t)(byte - 1u);
    } else {
        d->buf[d->len++] = byte;
        d->left--;
    }
    return LINK_PENDING;
}

void link_decoder_frame(const link_decoder_t *d, link_frame_t *f)
{
    f->type = d->buf[0];
    f->flags = d->buf[1];
    f->seq = (uint16_t)(d->buf[2] | ((uint16_t)d->buf[3] << 8));
    f->payload = d->buf + LINK_HEADER_SIZE;
    f->payload_len = (uint8_t)(d->frame_len - LINK_MIN_FRAME);
}

size_t link_frame_encode(uint8_t type, uint8_t flags, uint16_t seq, const uint8_t *payload,
                         size_t payload_len, uint8_t *out, size_t cap)
{
    uint8_t raw[LINK_MAX_FRAME];
    if (payload_len > LINK_MAX_PAYLOAD) return 0;
    raw[0] = type;
    raw[1] = flags;
    raw[2] = (uint8_t)(seq & 0xFFu);
    raw[3] = (uint8_t)(seq >> 8);
    for (size_t i = 0; i < payload_len; i++) {
        raw[LINK_HEADER_SIZE + i] = payload[i];
    }
    size_t body = LINK_HEADER_SIZE + payload_len;
    uint16_t crc = crc16(raw, body);
    raw[body] = (uint8_t)(crc & 0xFFu);
    raw[body + 1u] = (uint8_t)(crc >> 8);
    if (cap < 1u) return 0;
    size_t n = cobs_encode(raw, body + LINK_CRC_SIZE, out, cap - 1u);
    if (n == 0) return 0;
    out[n] = 0;
    return n + 1u;
}
