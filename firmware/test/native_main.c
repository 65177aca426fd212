/* Host test executable (built with ASan/UBSan): reads requests from stdin, runs the
 * batch entry points of native_api.c and writes the results to stdout, little-endian.
 * Request: uint32 kind, then the arrays of that kind (see hil/native.py). */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#include "native_api.h"
#include "pieces.h"

#define NDIFF (PIECES_MAX_DEGREE + 1)

static void *read_array(size_t count, size_t size)
{
    void *p = malloc(count * size + 1);
    if (p == NULL || fread(p, size, count, stdin) != count) {
        fprintf(stderr, "native_main: short read\n");
        exit(2);
    }
    return p;
}

static uint32_t read_u32(void)
{
    uint32_t v;
    if (fread(&v, sizeof v, 1, stdin) != 1) {
        fprintf(stderr, "native_main: short read\n");
        exit(2);
    }
    return v;
}

static void write_array(const void *p, size_t count, size_t size)
{
    if (fwrite(p, size, count, stdout) != count) {
        exit(3);
    }
}

int main(void)
{
    uint32_t kind;
    while (fread(&kind, sizeof kind, 1, stdin) == 1) {
        if (kind == 1) {
            uint32_t n = read_u32(), steps = read_u32();
            int64_t *diffs = read_array((size_t)n * NDIFF, sizeof(int64_t));
            uint8_t *deg = read_array(n, 1);
            int32_t *sp = malloc((size_t)n * steps * sizeof(int32_t) + 1);
            int64_t *d0 = malloc((size_t)n * steps * sizeof(int64_t) + 1);
            int64_t *fin = malloc((size_t)n * NDIFF * sizeof(int64_t));
            fd_batch(n, diffs, deg, steps, sp, d0, fin);
            write_array(sp, (size_t)n * steps, sizeof(int32_t));
            write_array(d0, (size_t)n * steps, sizeof(int64_t));
            write_array(fin, (size_t)n * NDIFF, sizeof(int64_t));
            free(diffs); free(deg); free(sp); free(d0); free(fin);
        } else if (kind == 2) {
            uint32_t n = read_u32(), steps = read_u32();
            int32_t *coeffs = read_array((size_t)n * NDIFF, sizeof(int32_t));
            uint8_t *deg = read_array(n, 1);
            uint8_t *shift = read_array(n, 1);
            uint16_t *u0 = read_array(n, sizeof(uint16_t));
            int32_t *out = malloc((size_t)n * steps * sizeof(int32_t) + 1);
            horner_batch(n, coeffs, deg, shift, u0, steps, out);
            write_array(out, (size_t)n * steps, sizeof(int32_t));
            free(coeffs); free(deg); free(shift); free(u0); free(out);
        } else if (kind == 3) {
            uint32_t n = read_u32();
            uint16_t *a = read_array(n, sizeof(uint16_t));
            int16_t *s = malloc((size_t)n * sizeof(int16_t) + 1);
            int16_t *c = malloc((size_t)n * sizeof(int16_t) + 1);
            trig_batch(n, a, s, c);
            write_array(s, n, sizeof(int16_t));
            write_array(c, n, sizeof(int16_t));
            free(a); free(s); free(c);
        } else if (kind == 4 || kind == 5) {
            size_t w = kind == 4 ? sizeof(int32_t) : sizeof(int64_t);
            int32_t op = (int32_t)read_u32();
            uint32_t n = read_u32();
            void *a = read_array(n, w), *b = read_array(n, w);
            void *out = malloc((size_t)n * w + 1);
            if (kind == 4) {
                fx_batch32(op, a, b, out, n);
            } else {
                fx_batch64(op, a, b, out, n);
            }
            write_array(out, n, w);
            free(a); free(b); free(out);
        } else {
            fprintf(stderr, "native_main: unknown request %u\n", (unsigned)kind);
            return 2;
        }
    }
    return 0;
}
