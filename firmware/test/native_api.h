/* Batch entry points for the host test suite (see native_api.c). */
#ifndef ARMLOOP_NATIVE_API_H
#define ARMLOOP_NATIVE_API_H

#include <stdint.h>

enum {
    FX_ADD_WRAP32 = 0,
    FX_SUB_WRAP32,
    FX_SHL_WRAP32,
    FX_ADD_SAT32,
    FX_RSHR32,
    FX_ASR32,
    FX_MULHI_S32_U16,
    FX_DIV32,
    FX_MOD32,
    FX_MUL16X16,
    FX_SAT16,
    FX_ADD_WRAP16
};

enum { FX_ADD_WRAP64 = 0, FX_SAT32_OF64, FX_ASR64 };

void fx_batch32(int32_t op, const int32_t *a, const int32_t *b, int32_t *out, uint32_t n);
void fx_batch64(int32_t op, const int64_t *a, const int64_t *b, int64_t *out, uint32_t n);
void fd_batch(uint32_t n, const int64_t *diffs, const uint8_t *degree, uint32_t steps,
              int32_t *setpoints, int64_t *d0, int64_t *final_state);
void horner_batch(uint32_t n, const int32_t *coeffs, const uint8_t *degree, const uint8_t *shift,
                  const uint16_t *u0, uint32_t steps, int32_t *out);
void trig_batch(uint32_t n, const uint16_t *angle, int16_t *sin_out, int16_t *cos_out);

#endif
