/* The motion envelope: every joint's piece is checked before its slot is committed.
 *
 * The producer (the link layer) loads a frame's joints into the slot it fills, then
 * checks them here before it answers the frame: rt_env_begin, then rt_env_run as often
 * as the main loop runs, a bounded number of states per call (the link keeps serving
 * bytes meanwhile, and an ESTOP is never held up), until it returns a status. The check
 * steps each joint's forward differences exactly as the tick will and, at every state
 * k = 0..n of an n-tick piece, refuses (the integer reference is
 * armloop.codegen.envelope, docs/safety.md):
 *   BAD_PIECE      a difference beyond the bytes the AVR's pass keeps (RT_FD_BYTES_k);
 *   LIMIT          a setpoint outside the position limits, or a state from which a STOP
 *                  (at a_max) would end beyond them;
 *   SPEED / ACCEL  |D1| / |D2| beyond the bounds compiled from v_max / a_max;
 *   DISCONTINUOUS  a first state not continuing the previous piece's end (or, for the
 *                  first piece of a move, not at rest).
 * Only the main loop calls these. */
#ifndef ARMLOOP_RUNTIME_ENVELOPE_H
#define ARMLOOP_RUNTIME_ENVELOPE_H

#include <stdint.h>

#include "pieces.h"
#include "queue.h"

/* rt_env_run: the check is not finished yet. */
#define RT_ENV_BUSY 0xFEu
/* Joint-states rt_env_run checks per call. */
#ifndef RT_ENV_STATES_PER_RUN
#define RT_ENV_STATES_PER_RUN 16u
#endif

/* One joint's envelope constants (armloop_runtime.h RT_ENV_JOINTS, in flash). */
typedef struct {
    int32_t v_lim, a_lim; /* D1 >> SPEED_SHIFT in [-v_lim, v_lim), D2 >> ACCEL_SHIFT alike */
    int32_t lo8, hi8;     /* position limits, counts Q8 */
    int32_t half_decel;   /* the stop's a_max / 2, units of 2^v_shift, rounded up */
    int32_t brake_zone;   /* room (Q8) from which no stop can reach the limit */
    int32_t slack8;       /* braking slack, counts Q8 */
    int32_t cont_q8;      /* continuity of the position, counts Q8 */
    int32_t cont_v;       /* continuity of v', units of 2^v_shift */
    uint32_t brake_mul;   /* (u * u) << brake_shift <= room * brake_mul */
    uint8_t v_shift, brake_shift; /* v' = D1 >> v_shift (the braking and continuity tests) */
} rt_env_joint_t;

/* Check joints first..first+count-1 of slot s (loaded with its ticks and flags, not
 * committed; a LAST slot's state n is not checked: never output). continues: the
 * slot follows a committed piece that was not LAST (continuity with its end), else it
 * starts a move (at rest). */
void rt_env_begin(const rt_slot_t *s, uint8_t first, uint8_t count, uint8_t continues);
/* Check up to RT_ENV_STATES_PER_RUN states: RT_ENV_BUSY, or the ACK status (OK or the
 * first refusal's). */
uint8_t rt_env_run(void);
/* The checked joints' ends become the next piece's start (their slot is committed). */
void rt_env_accept(void);
/* Abandon a check in progress. */
void rt_env_cancel(void);
/* The refusal's joint and state (valid after rt_env_run refused). */
uint8_t rt_env_refused_joint(void);
uint16_t rt_env_refused_tick(void);

#endif
