/* The link codec (firmware/src/link) on the host, for the test suite.
 *
 * Built as a shared library, it exposes the codec to Python through ctypes (ln_*).
 * Built with -DLINK_NATIVE_MAIN (the ASan/UBSan executable), it also has a main():
 *
 *   link_native decode          stdin bytes -> one line per delimiter: "<outcome>" or
 *                               "0 <hex of the good frame>", then "counts d c0..c5"
 *   link_native fuzz N SEED     N generated inputs through the decoder, checked against
 *                               an independent batch decoder; prints the tallies
 */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "link/cobs.h"
#include "link/crc16.h"
#include "link/frame.h"

static link_decoder_t g_dec;

uint16_t ln_crc16(const uint8_t *data, uint32_t n) { return crc16(data, n); }

uint32_t ln_cobs_encode(const uint8_t *in, uint32_t n, uint8_t *out, uint32_t cap)
{
    return (uint32_t)cobs_encode(in, n, out, cap);
}

int32_t ln_cobs_decode(const uint8_t *in, uint32_t n, uint8_t *out, uint32_t cap)
{
    return cobs_decode(in, n, out, cap);
}

uint32_t ln_frame_encode(uint8_t type, uint8_t flags, uint16_t seq, const uint8_t *payload,
                         uint32_t n, uint8_t *out, uint32_t cap)
{
    return (uint32_t)link_frame_encode(type, flags, seq, payload, n, out, cap);
}

void ln_reset(void) { link_decoder_init(&g_dec); }

uint32_t ln_decoder_size(void) { return (uint32_t)sizeof(link_decoder_t); }

/* Feed n bytes to the persistent decoder. For each delimiter, writes its outcome to
 * outcomes[] (up to max_outcomes); for each good frame, appends its length byte and
 * its decoded bytes (header, payload, CRC) to frames[] (up to frames_cap). counts[]
 * receives delimiters then the six outcome counters. Returns the number of delimiters
 * seen in this call. */
uint32_t ln_feed(const uint8_t *in, uint32_t n, uint8_t *outcomes, uint32_t max_outcomes,
                 uint8_t *frames, uint32_t frames_cap, uint32_t *frames_len, uint32_t *counts)
{
    uint32_t seen = 0, flen = 0;
    for (uint32_t i = 0; i < n; i++) {
        link_outcome_t r = link_decoder_feed(&g_dec, in[i]);
        if (r == LINK_PENDING) continue;
        if (seen < max_outcomes) outcomes[seen] = (uint8_t)r;
        seen++;
        if (r == LINK_OK && flen + 1u + g_dec.frame_len <= frames_cap) {
            frames[flen++] = g_dec.frame_len;
            memcpy(frames + flen, g_dec.buf, g_dec.frame_len);
            flen += g_dec.frame_len;
        }
    }
    *frames_len = flen;
    counts[0] = g_dec.delimiters;
    for (uint32_t k = 0; k < LINK_OUTCOMES; k++) counts[1u + k] = g_dec.counts[k];
    return seen;
}

/* The last good frame's fields, through the public accessor. */
void ln_last_frame(uint8_t *type, uint8_t *flags, uint16_t *seq, uint8_t *payload,
                   uint8_t *payload_len)
{
    link_frame_t f;
    link_decoder_frame(&g_dec, &f);
    *type = f.type;
    *flags = f.flags;
    *seq = f.seq;
    *payload_len = f.payload_len;
    memcpy(payload, f.payload, f.payload_len);
}

#ifdef LINK_NATIVE_MAIN
#include <stdio.h>
#include <stdlib.h>

static int fail(const char *what, unsigned long long iter)
{
    fprintf(stderr, "link_native: check failed at input %llu: %s\n", iter, what);
    return 1;
}

static uint64_t g_rng;

static uint64_t rnd(void) /* splitmix64: fixed seed, same sequence everywhere */
{
    uint64_t z = (g_rng += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static uint32_t below(uint32_t n) { return (uint32_t)(rnd() % n); }

/* The outcome of one candidate by the batch route (cobs_decode + crc16): an
 * implementation independent of the streaming state machine. */
static link_outcome_t reference(const uint8_t *c, size_t n, uint8_t *dec, int32_t *dlen)
{
    *dlen = -1;
    if (n == 0) return LINK_EMPTY;
    if (n > LINK_MAX_ENCODED) return LINK_TOO_LONG;
    int32_t m = cobs_decode(c, n, dec, LINK_MAX_FRAME);
    if (m < 0) return LINK_BAD_COBS;
    if ((uint32_t)m < LINK_MIN_FRAME) return LINK_TOO_SHORT;
    uint16_t want = (uint16_t)(dec[m - 2] | ((uint16_t)dec[m - 1] << 8));
    if (crc16(dec, (size_t)m - LINK_CRC_SIZE) != want) return LINK_BAD_CRC;
    *dlen = m;
    return LINK_OK;
}

enum { STREAM_MAX = 1024 };

typedef struct {
    uint8_t bytes[STREAM_MAX];
    size_t n;
} stream_t;

static void put(stream_t *s, const uint8_t *p, size_t n)
{
    if (n > STREAM_MAX - s->n) n = STREAM_MAX - s->n;
    memcpy(s->bytes + s->n, p, n);
    s->n += n;
}

static size_t random_frame(uint8_t *wire, uint8_t *raw_payload, size_t *plen)
{
    size_t n = below(LINK_MAX_PAYLOAD + 1u);
    if (below(4) == 0) n = LINK_MAX_PAYLOAD;
    for (size_t i = 0; i < n; i++) {
        /* zeros are frequent in real payloads (small integers, high bytes) */
        raw_payload[i] = below(3) == 0 ? 0 : (uint8_t)rnd();
    }
    *plen = n;
    return link_frame_encode((uint8_t)rnd(), (uint8_t)rnd(), (uint16_t)rnd(), raw_payload, n,
                             wire, LINK_MAX_WIRE);
}

static void mutate(uint8_t *w, size_t *n, size_t cap)
{
    uint32_t kinds = 1 + below(3);
    for (uint32_t k = 0; k < kinds; k++) {
        switch (below(6)) {
        case 0: /* flip a bit */
            if (*n) w[below((uint32_t)*n)] ^= (uint8_t)(1u << below(8));
            break;
        case 1: /* replace a byte */
            if (*n) w[below((uint32_t)*n)] = (uint8_t)rnd();
            break;
        case 2: /* delete a byte */
            if (*n) {
                size_t at = below((uint32_t)*n);
                memmove(w + at, w + at + 1, *n - at - 1);
                (*n)--;
            }
            break;
        case 3: /* insert a byte */
            if (*n < cap) {
                size_t at = below((uint32_t)*n + 1u);
                memmove(w + at + 1, w + at, *n - at);
                w[at] = (uint8_t)rnd();
                (*n)++;
            }
            break;
        case 4: /* truncate */
            if (*n) *n = below((uint32_t)*n);
            break;
        default: /* duplicate a run: makes overlong candidates */
            if (*n) {
                size_t at = below((uint32_t)*n), len = 1 + below((uint32_t)(*n - at));
                if (len > cap - *n) len = cap - *n;
                memmove(w + at + len, w + at, *n - at);
                (*n) += len;
            }
            break;
        }
    }
}

static int fuzz(unsigned long long iterations, uint64_t seed)
{
    static link_decoder_t d;
    uint8_t payload[LINK_MAX_PAYLOAD], wire[LINK_MAX_WIRE], ref[LINK_MAX_FRAME];
    uint8_t cand[STREAM_MAX];
    unsigned long long bytes = 0, planted = 0, planted_ok = 0;
    size_t cn = 0;         /* the candidate in progress, carried across inputs */
    int cand_overflow = 0; /* as the line carries a partial frame into the next bytes */
    g_rng = seed;
    link_decoder_init(&d);
    for (unsigned long long it = 0; it < iterations; it++) {
        stream_t s = {.n = 0};
        int plant = 0; /* the input ends with 0x00 + a valid frame that must be accepted */
        size_t plen = 0, wn;
        uint8_t mut[3 * LINK_MAX_WIRE];
        switch (below(4)) {
        case 0: /* valid frames back to back */
            for (uint32_t k = 1 + below(3); k; k--) {
                wn = random_frame(wire, payload, &plen);
                put(&s, wire, wn);
            }
            break;
        case 1: /* a mutated frame */
            wn = random_frame(wire, payload, &plen);
            memcpy(mut, wire, wn);
            mutate(mut, &wn, sizeof mut);
            put(&s, mut, wn);
            if (below(2)) put(&s, (const uint8_t *)"", 1);
            break;
        case 2: { /* random garbage, zeros rare or frequent */
            uint32_t len = below(160), zero_odds = below(2) ? 4 : 200;
            for (uint32_t k = 0; k < len; k++) {
                uint8_t b = below(zero_odds) == 0 ? 0 : (uint8_t)rnd();
                put(&s, &b, 1);
            }
            break;
        }
        default: /* garbage without a zero, then a valid frame twice */
            for (uint32_t k = below(100); k; k--) {
                uint8_t b = (uint8_t)(1u + below(255));
                put(&s, &b, 1);
            }
            wn = random_frame(wire, payload, &plen);
            put(&s, wire, wn);
            put(&s, wire, wn);
            break;
        }
        if (below(2)) {
            plant = 1;
            put(&s, (const uint8_t *)"", 1);
            wn = random_frame(wire, payload, &plen);
            put(&s, wire, wn);
        }

        /* Feed byte by byte; check each delimiter against the batch reference. */
        link_outcome_t last = LINK_PENDING;
        for (size_t i = 0; i < s.n; i++) {
            uint8_t b = s.bytes[i];
            uint32_t before[LINK_OUTCOMES], delims = d.delimiters;
            if (b == 0) memcpy(before, d.counts, sizeof before);
            link_outcome_t r = link_decoder_feed(&d, b);
            bytes++;
            if (b != 0) {
                if (r != LINK_PENDING) return fail("a non-zero byte ended a frame", it);
                if (cn < sizeof cand) cand[cn++] = b; else cand_overflow = 1;
                if (d.len > LINK_MAX_FRAME || d.enc_len > LINK_MAX_ENCODED)
                    return fail("decoder state out of bounds", it);
                continue;
            }
            if (r >= LINK_OUTCOMES) return fail("a delimiter gave no outcome", it);
            int32_t dlen;
            link_outcome_t want =
                cand_overflow ? LINK_TOO_LONG : reference(cand, cn, ref, &dlen);
            if (r != want) {
                fprintf(stderr, "outcome %d, reference %d, candidate of %zu bytes\n", r, want,
                        cn);
                return fail("streaming and batch decoders disagree", it);
            }
            if (r == LINK_OK &&
                (d.frame_len != (uint32_t)dlen || memcmp(d.buf, ref, (size_t)dlen) != 0))
                return fail("good frame differs from the batch decode", it);
            if (d.delimiters != delims + 1u) return fail("delimiter not counted once", it);
            for (uint32_t k = 0; k < LINK_OUTCOMES; k++)
                if (d.counts[k] != before[k] + (k == (uint32_t)r))
                    return fail("an outcome counted other than once", it);
            cn = 0;
            cand_overflow = 0;
            last = r;
        }
        if (plant) {
            /* The stream ends with 0x00 + a valid frame: its delimiter was the last byte. */
            planted++;
            if (last != LINK_OK) return fail("a valid frame after garbage was not accepted", it);
            link_frame_t f;
            link_decoder_frame(&d, &f);
            if (f.payload_len != plen || memcmp(f.payload, payload, plen) != 0)
                return fail("planted frame payload differs", it);
            planted_ok++;
        }
        uint32_t sum = 0;
        for (uint32_t k = 0; k < LINK_OUTCOMES; k++) sum += d.counts[k];
        if (sum != d.delimiters) return fail("delimiters != sum of outcomes", it);
    }
    printf("inputs %llu bytes %llu delimiters %lu planted %llu planted_ok %llu\n", iterations,
           bytes, (unsigned long)d.delimiters, planted, planted_ok);
    printf("counts");
    for (uint32_t k = 0; k < LINK_OUTCOMES; k++) printf(" %lu", (unsigned long)d.counts[k]);
    printf("\n");
    return 0;
}

static int decode_stdin(void)
{
    link_decoder_t d;
    link_decoder_init(&d);
    int c;
    while ((c = getchar()) != EOF) {
        link_outcome_t r = link_decoder_feed(&d, (uint8_t)c);
        if (r == LINK_PENDING) continue;
        printf("%d", (int)r);
        if (r == LINK_OK) {
            printf(" ");
            for (uint32_t i = 0; i < d.frame_len; i++) printf("%02x", d.buf[i]);
        }
        printf("\n");
    }
    printf("counts %lu", (unsigned long)d.delimiters);
    for (uint32_t k = 0; k < LINK_OUTCOMES; k++) printf(" %lu", (unsigned long)d.counts[k]);
    printf("\n");
    return 0;
}

int main(int argc, char **argv)
{
    if (argc == 2 && strcmp(argv[1], "decode") == 0) return decode_stdin();
    if (argc == 4 && strcmp(argv[1], "fuzz") == 0)
        return fuzz(strtoull(argv[2], NULL, 10), strtoull(argv[3], NULL, 0));
    fprintf(stderr, "usage: link_native decode | link_native fuzz N SEED\n");
    return 2;
}
#endif
