/* Batch entry points of the firmware's integer code for the host test suite.
 * Built as a shared library (ctypes) and linked into native_main.c (sanitizers). */
#include "native_api.h"

#include "fixed.h"
#include "pieces.h"
#include "trig.h"

void fx_batch32(int32_t op, const int32_t *a, const int32_t *b, int32_t *out, uint32_t n)
{
    uint32_t i;
    for (i = 0; i < n; i++) {
        int32_t x = a[i], y = b[i], r = 0;
        switch (op) {
        case FX_ADD_WRAP32: r = fx_add_wrap32(x, y); break;
        case FX_SUB_WRAP32: r = fx_sub_wrap32(x, y); break;
        case FX_SHL_WRAP32: r = fx_shl_wrap32(x, (uint8_t)(y & 31)); break;
        case FX_ADD_SAT32: r = fx_add_sat32(x, y); break;
        case FX_RSHR32: r = fx_rshr32(x, (uint8_t)(1 + (y & 31) % 31)); break;
        case FX_ASR32: r = x >> (y & 31); break;
        case FX_MULHI_S32_U16: r = fx_mulhi_s32_u16(x, (uint16_t)y); break;
        case FX_DIV32: r = (y == 0 || (x == INT32_MIN && y == -1)) ? 0 : x / y; break;
        case FX_MOD32: r = (y == 0 || (x == INT32_MIN && y == -1)) ? 0 : x % y; break;
        case FX_MUL16X16: r = fx_mul16x16((int16_t)x, (int16_t)y); break;
        case FX_SAT16: r = fx_sat16(x); break;
        case FX_ADD_WRAP16: r = fx_add_wrap16((int16_t)x, (int16_t)y); break;
        default: r = 0; break;
        }
        out[i] = r;
    }
}

void fx_batch64(int32_t op, const int64_t *a, const int64_t *b, int64_t *out, uint32_t n)
{
    uint32_t i;
    for (i = 0; i < n; i++) {
        switch (op) {
        case FX_ADD_WRAP64: out[i] = fx_add_wrap64(a[i], b[i]); break;
        case FX_SAT32_OF64: out[i] = fx_sat32(a[i]); break;
        case FX_ASR64: out[i] = a[i] >> (b[i] & 63); break;
        default: out[i] = 0; break;
        }
    }
}

void fd_batch(uint32_t n, const int64_t *diffs, const uint8_t *degree, uint32_t steps,
              int32_t *setpoints, int64_t *d0, int64_t *final_state)
{
    uint32_t v, s;
    uint8_t i;
    pieces_fd_t p;
    for (v = 0; v < n; v++) {
        pieces_fd_load(&p, &diffs[v * (PIECES_MAX_DEGREE + 1)], degree[v]);
        for (s = 0; s < steps; s++) {
            d0[v * steps + s] = pieces_fd_position(&p);
            setpoints[v * steps + s] = pieces_fd_step(&p);
        }
        for (i = 0; i <= PIECES_MAX_DEGREE; i++) {
            final_state[v * (PIECES_MAX_DEGREE + 1) + i] = (int64_t)p.d[i];
        }
    }
}

void horner_batch(uint32_t n, const int32_t *coeffs, const uint8_t *degree, const uint8_t *shift,
                  const uint16_t *u0, uint32_t steps, int32_t *out)
{
    uint32_t v, s;
    pieces_horner_t p;
    for (v = 0; v < n; v++) {
        pieces_horner_load(&p, &coeffs[v * (PIECES_MAX_DEGREE + 1)], degree[v], shift[v]);
        p.u = u0[v];
        for (s = 0; s < steps; s++) {
            out[v * steps + s] = pieces_horner_step(&p);
        }
    }
}

void trig_batch(uint32_t n, const uint16_t *angle, int16_t *sin_out, int16_t *cos_out)
{
    uint32_t i;
    for (i = 0; i < n; i++) {
        sin_out[i] = trig_sin_q15(angle[i]);
        cos_out[i] = trig_cos_q15(angle[i]);
    }
}
