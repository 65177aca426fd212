/* The firmware runtime: Timer1 control tick, piece queue, safety states.
 *
 * Contexts: the control ISR (Timer1 compare A) is the only consumer of the piece
 * queue and the only writer of the state machine; the main loop (the link layer,
 * through rt_link_poll) is the only producer of pieces and sends commands as
 * one-byte requests that the ISR takes at its next tick. See docs/firmware.md.
 *
 * Units: positions in encoder counts (Q8 where named _q8), time in ticks,
 * duty in +-ARMLOOP_PWM_TOP, torque in N*m Q(ARMLOOP_TORQUE_FRAC_BITS). */
#ifndef ARMLOOP_RUNTIME_H
#define ARMLOOP_RUNTIME_H

#include <stdint.h>

#include "armloop_model.h"
#include "armloop_runtime.h"

/* Board states RT_STATE_*, fault codes RT_FAULT_*, RT_LIMP_CONFIRM and RT_PIECE_LAST:
 * generated from the protocol table (docs/protocol.md). */
#include "armloop_protocol.h"

/* Command results are ACK status codes (LINK_ACK_*). */
#define RT_OK LINK_ACK_OK
#define RT_BAD_STATE LINK_ACK_BAD_STATE
#define RT_NOT_AT_START LINK_ACK_NOT_AT_START
#define RT_BAD_CONFIRM LINK_ACK_BAD_CONFIRM
#define RT_UNHOMED LINK_ACK_UNHOMED
#define RT_NO_HOMING LINK_ACK_NO_HOMING

/* Consecutive overrunning ticks that latch RT_FAULT_OVERRUN. */
#define RT_OVERRUN_FAULT_TICKS 8u

/* A snapshot of the runtime for reports (copied with interrupts off). */
typedef struct {
    uint32_t tick;                       /* control ticks since boot */
    uint32_t traj_next;                  /* RUN: trajectory tick of the next output */
    uint32_t isr_cycles_last;            /* CPU cycles of the last tick, on-chip measured */
    uint32_t isr_cycles_worst;           /* worst since boot (or since rt_reset_worst) */
    uint16_t overruns;                   /* ticks that ran past the next compare match */
    uint8_t state;                       /* RT_STATE_* */
    uint8_t fault;                       /* latched RT_FAULT_*, 0 none */
    uint8_t fault_joint;                 /* joint of the fault, 0xFF none */
    uint8_t queue_used;                  /* committed piece slots */
    uint8_t reset_cause;                 /* MCUSR at boot */
    uint8_t encoder_errors;              /* invalid quadrature transitions (saturating) */
    uint8_t homed;                       /* bit j: joint j's pose is known */
    int32_t setpoint_q8[ARMLOOP_N_JOINTS]; /* last commanded position */
    int32_t q_meas[ARMLOOP_N_JOINTS];    /* last measured position, counts */
    int16_t duty[ARMLOOP_N_JOINTS];      /* last duty written */
    int32_t torque[ARMLOOP_N_JOINTS];    /* last commanded torque */
} rt_status_t;

/* ---- commands (main loop) ---- */
/* Begin the queued move: state HOLD, every joint homed and the first piece within 1 count
 * of the hold. */
uint8_t rt_cmd_start(void);
/* Controlled stop: decelerate at a_max, flush, hold (no fault). */
uint8_t rt_cmd_stop(void);
/* Hold the last commanded pose at once, flush, latch RT_FAULT_ESTOP. Never limp. */
void rt_cmd_estop(void);
/* Cut torque; only with confirm == RT_LIMP_CONFIRM. */
uint8_t rt_cmd_limp(uint32_t confirm);
/* Leave FAULT (or LIMP) for HOLD at the current pose; code must match the latched fault. */
uint8_t rt_cmd_clear_fault(uint8_t code);
/* Homing (homing.h): action 0 searches `joints` (bit j = joint j; each must have a search
 * method), 1 states the rest joints of `joints` are at rest now; state HOLD. */
uint8_t rt_cmd_home(uint8_t joints, uint8_t action);
/* The link is lost: RUN stops as rt_cmd_stop, then FAULT; otherwise latch and hold. */
void rt_cmd_link_lost(void);
/* Copy the runtime state. */
void rt_get_status(rt_status_t *st);
/* Forget the worst ISR time measured so far. */
void rt_reset_worst(void);

/* ---- hooks the link layer provides (weak no-op defaults in main.c) ---- */
void rt_link_init(void);
/* Called from the main loop as often as it runs; must not block. */
void rt_link_poll(void);

/* ---- inside the runtime ---- */
/* the control tick, called by the Timer1 vector from inline asm (so "used": link-time
 * optimisation sees no C caller) */
void rt_tick(void) __attribute__((used));
void rt_safety_init(uint8_t reset_cause);
extern volatile uint32_t rt_tick_count;

#endif
