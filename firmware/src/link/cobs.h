/* Consistent Overhead Byte Stuffing (Cheshire & Baker), without the delimiter.
 * Same encoding as the Python `cobs` package: a group code of 0xFF carries 254 data
 * bytes and no implied zero, and a new group after it starts only if input remains. */
#ifndef ARMLOOP_LINK_COBS_H
#define ARMLOOP_LINK_COBS_H

#include <stddef.h>
#include <stdint.h>

/* Bytes COBS needs for n input bytes: n + 1 + n / 254. */
#define COBS_MAX_ENCODED(n) ((n) + 1u + (n) / 254u)

/* Encode n bytes into out (capacity cap). Returns the encoded length (no zero in it),
 * or 0 if cap is too small. in and out must not overlap. */
size_t cobs_encode(const uint8_t *in, size_t n, uint8_t *out, size_t cap);

/* Decode n bytes (no zero among them) into out (capacity cap). Returns the decoded
 * length, or -1 if the input is not valid COBS (a zero byte, a group running past the
 * end) or does not fit. */
int32_t cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap);

#endif
