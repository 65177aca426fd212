/* Safety: the state machine of the control tick (boot hold, stop, faults, limp) and
 * the limits. Only the control ISR calls these; the main loop talks to it through
 * the rt_cmd_* requests of runtime.h. Rules (docs/firmware.md):
 *   - at boot, once every sensor has a reading, hold the measured pose
 *     (controller reset on it, gravity feed-forward); LIMP only before that;
 *   - a fault holds the last commanded pose the same way, and latches;
 *   - STOP, an underrun and a lost link decelerate at a_max to rest first;
 *   - LIMP (no torque) only on an explicit, confirmed command;
 *   - trajectory setpoints and every hold pose are clamped into the position limits; a
 *     measured position beyond a limit by more than the margin latches POSITION_LIMIT;
 *   - the drive watch (safety_monitor) latches TRACKING, STUCK and RUNAWAY;
 *   - HOMING (homing.h) searches the joints' references; the e-stop input latches
 *     ESTOP_INPUT. */
#ifndef ARMLOOP_RUNTIME_SAFETY_H
#define ARMLOOP_RUNTIME_SAFETY_H

#include <stdint.h>

#include "armloop_model.h"
#include "pieces.h"
#include "queue.h"
#include "homing.h"
#include "runtime.h"

/* One joint's drive-watch constants (armloop_runtime.h RT_MONITOR_JOINTS). */
typedef struct {
    int32_t error_q8;     /* following-error bound, counts Q8 */
    int32_t torque_limit; /* the control step's torque clamp */
    int32_t push;         /* a quarter of it */
    uint16_t track_ticks; /* ticks beyond error_q8 that latch TRACKING */
    uint16_t stuck_ticks; /* ticks at the limit without motion that latch STUCK */
    uint8_t limp;         /* on_drive_fault = "limp" */
} rt_monitor_joint_t;

typedef struct {
    armloop_state_t ctl;                   /* the generated controller's state */
    int32_t hold_q8[ARMLOOP_N_JOINTS];     /* the pose held in HOLD / FAULT / after stops */
    pieces_fd_t *stop;                     /* STOPPING: the deceleration pieces, [N] (the
                                              running slot, kept: rt_queue_keep_front) */
    rt_slot_t *run_slot;                   /* RUN: the queue's front slot, being run */
    uint16_t piece_left;                   /* ticks left in the front piece (RUN) */
    uint16_t overruns;
    /* (bytes before the last nine: armloop.hil.prediction reads state and fault from the
     * end of the struct) */
    uint8_t fault_after_stop_joint;        /* the joint of fault_after_stop (0xFF none) */
    uint8_t cut;                           /* bit j: joint j's drive cut (on_drive_fault) */
    uint8_t overrun_run;                   /* consecutive overrunning ticks */
    uint8_t state;
    uint8_t fault;
    uint8_t fault_joint;
    uint8_t fault_after_stop;              /* fault to latch when STOPPING ends */
    uint8_t stop_moving;                   /* bit j: joint j still decelerating */
    uint8_t stop_negative;                 /* bit j: joint j was moving toward negative */
    uint8_t booted;
    uint8_t reset_cause;
    uint8_t encoder_errors_seen;
} rt_safety_t;

extern rt_safety_t rt_s;
/* The control step's inputs (isr.c). rt_in.q_des is also the last commanded position
 * (the status' setpoint_q8): the tick's setpoint stage writes it, nothing else does
 * but the holds that set it to the held pose. */
extern armloop_inputs_t rt_in;

/* Start of a tick, sensors read into rt_in.q_meas: boot, pending commands, fault checks. */
void safety_begin_tick(void);
/* The running slot (rt_s.run_slot) has produced its last output, rt_in.q_des: next
 * piece, hold or underrun. */
void safety_piece_done(void);
/* STOPPING: one tick of every joint's deceleration into in->q_des/qd_des/qdd_des. */
void safety_stop_step(armloop_inputs_t *in);
/* LIMP: duty and torque 0. */
void safety_cut_outputs(armloop_outputs_t *out);
/* Latch a fault and hold the last commanded pose (flushes the queue). */
void safety_fault(uint8_t code, uint8_t joint);
/* This tick overran: count it; RT_OVERRUN_FAULT_TICKS in a row latch OVERRUN. */
void safety_overran(void);
/* After the control step: the drive watch (TRACKING, STUCK, RUNAWAY: codegen/monitor.py)
 * on this tick's setpoints, measured positions and commanded torques. */
void safety_monitor(const int32_t *torque);
/* The joints of rt_s.cut: duty and torque 0. */
void safety_cut_joints(armloop_outputs_t *out);
/* Joint j's count moved by d (homing): its controller, hold pose, setpoint and drive
 * watch move with it, so nothing moves on the arm. */
void safety_shift_joint(uint8_t j, int32_t d);

/* After the control step: LIMP cuts torque. The generated step outputs 0 in mode LIMP
 * (which the tick sets exactly in state LIMP) and bounds the duty to +-ARMLOOP_PWM_TOP in
 * every other mode; the cut here keeps "no torque in LIMP" the runtime's own rule, and
 * HAL_DRIVE bounds the magnitude it writes to the 8-bit OCR. */
static inline void safety_limit_outputs(armloop_outputs_t *out)
{
    if (rt_s.state == RT_STATE_LIMP) {
        safety_cut_outputs(out);
        return;
    }
    if (rt_s.cut) {
        safety_cut_joints(out);
    }
    if (rt_s.state == RT_STATE_HOMING) {
        homing_limit(out->torque, out->duty);
    }
}

/* Record the overrun outcome of this tick. */
static inline void safety_overrun(uint8_t overran)
{
    if (overran) {
        safety_overran();
    } else {
        rt_s.overrun_run = 0;
    }
}

#endif
