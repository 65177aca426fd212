/* The tick's state machine and limits: see safety.h and docs/firmware.md. */
#include "safety.h"

#include <string.h>

#include <avr/interrupt.h>
#include <avr/pgmspace.h>
#include <util/atomic.h>

#include "fixed.h"
#include "fd_bits.h"
#include "fd_step.h"
#include "hal.h"
#include "runtime.h"

rt_safety_t rt_s;

/* One-byte requests: written by the main loop, taken and cleared by the ISR. The
 * ISR cannot be interrupted by the main loop, so a take-and-clear never loses a
 * request written before it, and a one-byte store is atomic. Each request also sets
 * its bit in req_any, both with interrupts off, so a tick sees both or neither: the
 * tick tests the one byte (and takes the requests by its bits); the six bytes are
 * what the HIL rig watches at each tick's start (hil/prediction.py, RAM_WATCH). */
static volatile uint8_t req_start, req_stop, req_estop, req_limp, req_clear, req_link_lost;
static volatile uint8_t req_any;
#define REQ_START 0x01u
#define REQ_STOP 0x02u
#define REQ_ESTOP 0x04u
#define REQ_LIMP 0x08u
#define REQ_CLEAR 0x10u
#define REQ_LINK_LOST 0x20u
/* The front slot rt_cmd_start checked (valid with REQ_START). */
static rt_slot_t *start_slot;

/* Deceleration per joint, counts/tick^2 in Q40 (a_max of the model), and negated. */
static const int64_t decel_q40[ARMLOOP_N_JOINTS] PROGMEM = RT_DECEL_Q40;
static const int64_t decel_neg_q40[ARMLOOP_N_JOINTS] PROGMEM = RT_DECEL_NEG_Q40;

#define ALL_JOINTS ((uint8_t)((1u << ARMLOOP_N_JOINTS) - 1u))

/* (int32_t)(D0 >> 32): a 4-byte load on the AVR (avr-gcc would call __lshrdi3) */
static int32_t fd_q8(const pieces_fd_t *p)
{
    return RT_FD_BITS(&p->d[0], 32);
}

static void hold_here(void)
{
    memcpy(rt_s.hold_q8, rt_in.q_des, sizeof rt_s.hold_q8);
}

void safety_fault(uint8_t code, uint8_t joint)
{
    if (rt_s.fault == RT_FAULT_NONE) {
        rt_s.fault = code;
        rt_s.fault_joint = joint;
    }
    if (rt_s.state != RT_STATE_LIMP) {
        hold_here();
        rt_s.state = RT_STATE_FAULT;
    }
    rt_queue_flush();
}

/* 64-bit moves as 32-bit halves: avr-gcc copies 8 bytes in a byte loop. */
static inline void copy_u64(uint64_t *dst, const uint64_t *src)
{
    uint32_t lo, hi;
    memcpy(&lo, src, sizeof lo);
    memcpy(&hi, (const uint8_t *)src + 4, sizeof hi);
    memcpy(dst, &lo, sizeof lo);
    memcpy((uint8_t *)dst + 4, &hi, sizeof hi);
}

static inline void zero_u64(uint64_t *dst)
{
    uint32_t zero = 0u;
    memcpy(dst, &zero, sizeof zero);
    memcpy((uint8_t *)dst + 4, &zero, sizeof zero);
}

/* A stop piece that holds q: D0 = q << 32, nothing to add (outputs q, qd = qdd = 0). */
static void stop_piece_hold(pieces_fd_t *p, int32_t q)
{
    rt_fd_set_q8(&p->d[0], q);
    zero_u64(&p->d[1]);
    zero_u64(&p->d[2]);
}

/* Begin decelerating every joint from position d0 and velocity d1 (Q40 per tick): a
 * degree-2 piece D2 = -+a_max per moving joint; a joint at rest holds (stop_piece_hold),
 * so one pass of rt_fd_step steps them all. D3..D5 of the stop pieces are never written:
 * 0 since rt_safety_init. */
static void begin_stop(const pieces_fd_t *from, uint8_t fault)
{
    uint8_t j, bit = 1u, moving = 0u, negative = 0u;
    pieces_fd_t *p = rt_s.stop;
    if (from) {
        for (j = 0; j < ARMLOOP_N_JOINTS; j++, p++, from++) {
            copy_u64(&p->d[0], &from->d[0]);
            copy_u64(&p->d[1], &from->d[1]);
        }
    } else {
        for (j = 0; j < ARMLOOP_N_JOINTS; j++, p++) {
            rt_fd_set_q8(&p->d[0], rt_in.q_des[j]);
            zero_u64(&p->d[1]);
        }
    }
    p = rt_s.stop;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++, p++, bit = (uint8_t)(bit << 1)) {
        p->degree = 2;
        if (RT_FD_D1_ZERO(p)) {
            rt_s.hold_q8[j] = fd_q8(p);
            zero_u64(&p->d[2]);
        } else {
            const int64_t *a = &decel_neg_q40[j];
            uint32_t lo, hi;
            moving = (uint8_t)(moving | bit);
            if (RT_FD_D1_NEGATIVE(p)) {
                negative = (uint8_t)(negative | bit);
                a = &decel_q40[j];
            }
#if defined(__AVR__)
            lo = pgm_read_dword(a); /* inline lpm; memcpy_P is a byte loop */
            hi = pgm_read_dword((const uint8_t *)a + 4);
#else
            memcpy_P(&lo, a, sizeof lo);
            memcpy_P(&hi, (const uint8_t *)a + 4, sizeof hi);
#endif
            memcpy(&p->d[2], &lo, sizeof lo);
            memcpy((uint8_t *)&p->d[2] + 4, &hi, sizeof hi);
        }
    }
    rt_s.stop_moving = moving;
    rt_s.stop_negative = negative;
    rt_s.fault_after_stop = fault;
    rt_s.state = RT_STATE_STOPPING;
    rt_queue_flush();
}

static void stop_now_or_latch(uint8_t fault)
{
    if (rt_s.state == RT_STATE_RUN) {
        rt_slot_t *s = rt_queue_front();
        begin_stop(s ? s->joint : 0, fault);
    } else if (rt_s.state == RT_STATE_STOPPING) {
        if (fault != RT_FAULT_NONE && rt_s.fault_after_stop == RT_FAULT_NONE) {
            rt_s.fault_after_stop = fault;
        }
    } else if (fault != RT_FAULT_NONE) {
        if (rt_s.fault == RT_FAULT_NONE) {
            rt_s.fault = fault;
            rt_s.fault_joint = 0xFFu;
        }
        if (rt_s.state == RT_STATE_HOLD) {
            rt_s.state = RT_STATE_FAULT;
        }
        rt_queue_flush();
    } else {
        rt_queue_flush();
    }
}

static void hold_measured(void)
{
    const int32_t *q_meas = rt_in.q_meas;
    uint8_t j;
    armloop_control_reset(&rt_s.ctl, q_meas);
    for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
        rt_s.hold_q8[j] = fx_shl_wrap32(q_meas[j], 8);
    }
    memcpy(rt_in.q_des, rt_s.hold_q8, sizeof rt_s.hold_q8);
}

static uint8_t at_start(const rt_slot_t *s)
{
    uint8_t j;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
        int32_t d = fx_sub_wrap32(fd_q8(&s->joint[j]), rt_s.hold_q8[j]);
        if ((uint32_t)d + 256u > 512u) { /* more than one count away */
            return 0;
        }
    }
    return 1;
}

static inline void run_slot(rt_slot_t *s)
{
    rt_s.run_slot = s;
    rt_s.piece_left = s->ticks;
    rt_s.state = RT_STATE_RUN;
}

/* The pending commands, in a fixed order. A START alone needs no second at_start: the
 * main loop checked it (in HOLD, interrupts off) just before this tick, on the same
 * front slot, and only this tick's other requests can change the state, the held pose
 * or the queue. */
static void take_requests(void)
{
    uint8_t r = req_any;
    req_any = 0;
    if (r & REQ_ESTOP) {
        req_estop = 0;
        if (rt_s.state == RT_STATE_STOPPING) {
            rt_s.state = RT_STATE_HOLD; /* the pose commanded this instant is held */
        }
        safety_fault(RT_FAULT_ESTOP, 0xFFu);
    }
    if (r & REQ_LIMP) {
        req_limp = 0;
        rt_queue_flush();
        rt_s.state = RT_STATE_LIMP;
    }
    if (r & REQ_LINK_LOST) {
        req_link_lost = 0;
        stop_now_or_latch(RT_FAULT_LINK_LOSS);
    }
    if (r & REQ_STOP) {
        req_stop = 0;
        stop_now_or_latch(RT_FAULT_NONE);
    }
    if (r & REQ_CLEAR) {
        req_clear = 0;
        if (rt_s.state == RT_STATE_LIMP) {
            hold_measured();
            rt_s.state = RT_STATE_HOLD;
        } else if (rt_s.state == RT_STATE_FAULT) {
            rt_s.state = RT_STATE_HOLD;
        }
        if (rt_s.state == RT_STATE_HOLD) {
            rt_s.fault = RT_FAULT_NONE;
            rt_s.fault_joint = 0xFFu;
        }
    }
    if (r & REQ_START) {
        req_start = 0;
        if (rt_s.state == RT_STATE_HOLD) {
            rt_slot_t *s = r == REQ_START ? start_slot : rt_queue_front();
            if (s && (r == REQ_START || at_start(s))) {
                run_slot(s);
            }
        }
    }
}

/* A START alone (booted): the slot rt_cmd_start checked. Inline in the tick: the start
 * tick is one of the bench's worst. */
static inline void take_start_alone(void)
{
    req_any = 0;
    req_start = 0;
    if (rt_s.state == RT_STATE_HOLD && start_slot) {
        run_slot(start_slot);
    }
}

/* The boot hold and the pending commands; 0 while LIMP waits for the sensors. Out of
 * line, so the common tick (neither) saves no registers for them. */
static __attribute__((noinline)) uint8_t boot_and_requests(void)
{
    if (!rt_s.booted) {
        if (!hal_sensors_ready()) {
            return 0; /* LIMP until every sensor has a reading */
        }
        rt_s.booted = 1;
        hold_measured();
        rt_s.state = RT_STATE_HOLD;
        if (rt_s.reset_cause & _BV(WDRF)) {
            safety_fault(RT_FAULT_WATCHDOG_RESET, 0xFFu);
        }
    }
    if (req_any) {
        take_requests();
    }
    return 1;
}

void safety_begin_tick(void)
{
    uint8_t bad, r = req_any;

    if (!rt_s.booted || r) {
        if (r == REQ_START && rt_s.booted) {
            take_start_alone();
        } else if (!boot_and_requests()) {
            return;
        }
    }
    if (rt_s.state == RT_STATE_LIMP) {
        return;
    }
    bad = 0;
    RT_LIMIT_CHECK(rt_in.q_meas, bad);
    if (bad && rt_s.fault != RT_FAULT_POSITION_LIMIT) {
        safety_fault(RT_FAULT_POSITION_LIMIT, (uint8_t)(bad - 1u));
    }
    if (hal_encoder_errors != rt_s.encoder_errors_seen) {
        rt_s.encoder_errors_seen = hal_encoder_errors;
        safety_fault(RT_FAULT_ENCODER, 0xFFu);
    }
}

void safety_piece_done(void)
{
    rt_slot_t *next;
    uint8_t j;
    if (rt_s.run_slot->flags & RT_PIECE_LAST) {
        for (j = 0; j < ARMLOOP_N_JOINTS; j++) { /* words: cheaper than memcpy's bytes */
            rt_s.hold_q8[j] = rt_in.q_des[j];
        }
        rt_queue_pop();
        rt_s.state = RT_STATE_HOLD;
        return;
    }
    next = rt_queue_advance();
    if (next) {
        rt_s.run_slot = next;
        rt_s.piece_left = next->ticks;
        return;
    }
    /* Underrun: the piece's state is now the next tick's position and velocity (the
     * running slot is still the front: nothing was freed). */
    begin_stop(rt_s.run_slot->joint, RT_FAULT_UNDERRUN);
}

void safety_stop_step(armloop_inputs_t *in)
{
    uint8_t j, bit = 1u, moving;
    /* every joint: a moving one decelerates, one at rest outputs its hold_q8 */
    rt_fd_step(rt_s.stop, in);
    moving = rt_s.stop_moving;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++, bit = (uint8_t)(bit << 1)) {
        pieces_fd_t *p = &rt_s.stop[j];
        /* at rest once the velocity reaches zero or changes sign */
        if ((moving & bit) &&
            (RT_FD_D1_ZERO(p) ||
             RT_FD_D1_NEGATIVE(p) != (uint8_t)((rt_s.stop_negative & bit) != 0))) {
            moving = (uint8_t)(moving & ~bit);
            rt_s.hold_q8[j] = in->q_des[j];
            stop_piece_hold(p, in->q_des[j]);
        }
    }
    rt_s.stop_moving = moving;
    if (moving == 0) {
        rt_s.state = RT_STATE_HOLD;
        if (rt_s.fault_after_stop != RT_FAULT_NONE) {
            safety_fault(rt_s.fault_after_stop, 0xFFu);
            rt_s.fault_after_stop = RT_FAULT_NONE;
            memcpy(rt_s.hold_q8, in->q_des, sizeof rt_s.hold_q8);
        }
    }
}

void safety_cut_outputs(armloop_outputs_t *out)
{
    uint8_t j;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
        out->duty[j] = 0;
        out->torque[j] = 0;
    }
}

void safety_overran(void)
{
    if (rt_s.overruns != 0xFFFFu) {
        rt_s.overruns++;
    }
    if (++rt_s.overrun_run >= RT_OVERRUN_FAULT_TICKS) {
        rt_s.overrun_run = 0;
        if (rt_s.fault != RT_FAULT_OVERRUN) {
            safety_fault(RT_FAULT_OVERRUN, 0xFFu);
        }
    }
}

void rt_safety_init(uint8_t reset_cause)
{
    memset(&rt_s, 0, sizeof rt_s);
    memset(&rt_in, 0, sizeof rt_in);
    rt_s.state = RT_STATE_LIMP;
    rt_s.fault_joint = 0xFFu;
    rt_s.reset_cause = reset_cause;
}

/* ---- commands from the main loop ---- */

uint8_t rt_cmd_start(void)
{
    uint8_t r = RT_OK;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        rt_slot_t *s;
        if (rt_s.state != RT_STATE_HOLD) {
            r = RT_BAD_STATE;
        } else if ((s = rt_queue_front()) == 0 || !at_start(s)) {
            r = RT_NOT_AT_START;
        } else {
            req_start = 1;
            start_slot = s;
            req_any = (uint8_t)(req_any | REQ_START);
        }
    }
    return r;
}

/* Post a request: the flag and its bit in req_any with interrupts off (see req_any). */
static void post(volatile uint8_t *req, uint8_t bit)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        *req = 1;
        req_any = (uint8_t)(req_any | bit);
    }
}

uint8_t rt_cmd_stop(void)
{
    post(&req_stop, REQ_STOP);
    return RT_OK;
}

void rt_cmd_estop(void)
{
    post(&req_estop, REQ_ESTOP);
}

uint8_t rt_cmd_limp(uint32_t confirm)
{
    if (confirm != RT_LIMP_CONFIRM) {
        return RT_BAD_CONFIRM;
    }
    post(&req_limp, REQ_LIMP);
    return RT_OK;
}

uint8_t rt_cmd_clear_fault(uint8_t code)
{
    uint8_t st, fault;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        st = rt_s.state;
        fault = rt_s.fault;
    }
    if (st == RT_STATE_LIMP ? code != RT_FAULT_NONE : (st != RT_STATE_FAULT || code != fault)) {
        return RT_BAD_STATE;
    }
    post(&req_clear, REQ_CLEAR);
    return RT_OK;
}

void rt_cmd_link_lost(void)
{
    post(&req_link_lost, REQ_LINK_LOST);
}
