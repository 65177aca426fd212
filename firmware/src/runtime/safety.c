/* The tick's state machine and limits: see safety.h and docs/firmware.md. */
#include "safety.h"

#include <string.h>

#include "fixed.h"
#include "fd_bits.h"
#include "fd_step.h"
#include "hal.h"
#include "homing.h"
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
/* HOME (REQ_HOME): its joints and action, valid with the bit */
static volatile uint8_t req_home_joints, req_home_action;
#define REQ_START 0x01u
#define REQ_STOP 0x02u
#define REQ_ESTOP 0x04u
#define REQ_LIMP 0x08u
#define REQ_CLEAR 0x10u
#define REQ_LINK_LOST 0x20u
#define REQ_HOME 0x40u
/* The front slot rt_cmd_start checked (valid with REQ_START). */
static rt_slot_t *start_slot;

/* Deceleration per joint, counts/tick^2 in Q40 (a_max of the model): [j][0] = -a_max for
 * a joint moving up, [j][1] = +a_max for one moving down. */
static const int64_t decel_q40[ARMLOOP_N_JOINTS][2] BOARD_ROM = RT_DECEL_STOP_Q40;

#define ALL_JOINTS ((uint8_t)((1u << ARMLOOP_N_JOINTS) - 1u))
_Static_assert(ARMLOOP_N_JOINTS >= 1 && ARMLOOP_N_JOINTS <= 8, "one bit per joint in a byte");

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

/* The bytes of D1 and D2 a stop piece's pass reads: the widths with the chained pass
 * (fd_step.h), all 8 with pieces_fd_step_n. */
#ifdef RT_FD_STEP_ASM
#define STOP_D1_BYTES RT_FD_BYTES_1
#define STOP_D2_BYTES RT_FD_BYTES_2
#else
#define STOP_D1_BYTES 8
#define STOP_D2_BYTES 8
#endif

/* The low n bytes of the int64 hi:lo into d (n constant: folds to byte stores). */
static inline void put_low(uint64_t *d, uint32_t lo, uint32_t hi, uint8_t n)
{
    uint8_t *b = (uint8_t *)d;
    if (n >= 4u) {
        memcpy(b, &lo, sizeof lo);
        if (n >= 8u) {
            memcpy(b + 4, &hi, sizeof hi);
            return;
        }
        if (n > 4u) {
            b[4] = (uint8_t)hi;
        }
        if (n > 5u) {
            b[5] = (uint8_t)(hi >> 8);
        }
        if (n > 6u) {
            b[6] = (uint8_t)(hi >> 16);
        }
    } else {
        b[0] = (uint8_t)lo;
        if (n > 1u) {
            b[1] = (uint8_t)(lo >> 8);
        }
        if (n > 2u) {
            b[2] = (uint8_t)(lo >> 16);
        }
    }
}

/* A stop piece that holds q: D0 = q << 32, nothing to add (outputs q, qd = qdd = 0). */
static void stop_piece_hold(pieces_fd_t *p, int32_t q)
{
    rt_fd_set_q8(&p->d[0], q);
    put_low(&p->d[1], 0u, 0u, STOP_D1_BYTES);
    put_low(&p->d[2], 0u, 0u, STOP_D2_BYTES);
}

#if !defined(__AVR__)
/* D2 of a moving joint's stop piece: -+a_max. */
static inline void stop_decel(pieces_fd_t *p, const int64_t *a)
{
    uint32_t lo, hi;
    board_rom_copy(&lo, a, sizeof lo);
    board_rom_copy(&hi, (const uint8_t *)a + 4, sizeof hi);
    put_low(&p->d[2], lo, hi, STOP_D2_BYTES);
}
#endif

/* Degree 2 and D2 of every joint's stop piece from its D1: -a_max moving up, +a_max
 * moving down (decel_q40[j][0] / [1]), a joint at rest left for stop_joints_at_rest.
 * Returns the joints at rest (bits); *negative: the joints moving down. On the AVR one
 * loop by bytes: Y walks the pieces, Z the table (lpm Z+), only the STOP_D2_BYTES of D2
 * written and the top byte and zero test of D1 read in its STOP_D1_BYTES. */
static inline uint8_t stop_setup(pieces_fd_t *p, uint8_t *negative)
{
    uint8_t bit = 1u, neg = 0u, rest = 0u;
#if defined(__AVR__)
    const int64_t(*a)[2] = decel_q40;
    uint8_t n = ARMLOOP_N_JOINTS, t, two;
    __asm__ __volatile__(
        "ldi %[two], 2\n\t"
        "1:\n\t"
        "std Y+48, %[two]\n\t"
        "ldd __tmp_reg__, Y+8+%[w1]-1\n\t"
        "sbrs __tmp_reg__, 7\n\t"
        "rjmp 2f\n\t"
        /* moving down: +a_max */
        "or %[neg], %[bit]\n\t"
        "adiw r30, 8\n\t"
        ".irp k, 0,1,2,3,4,5,6,7\n\t"
        ".if \\k < %[w2]\n\t" "lpm __tmp_reg__, Z+\n\t" "std Y+16+\\k, __tmp_reg__\n\t" ".endif\n\t"
        ".endr\n\t"
        ".if %[w2] < 8\n\t" "adiw r30, 8-%[w2]\n\t" ".endif\n\t"
        "rjmp 4f\n\t"
        /* D1 >= 0: zero? */
        "2:\n\t"
        "tst __tmp_reg__\n\t"
        ".irp k, 0,1,2,3,4,5,6\n\t"
        ".if \\k < %[w1]-1\n\t" "ldd %[t], Y+8+\\k\n\t" "or __tmp_reg__, %[t]\n\t" ".endif\n\t"
        ".endr\n\t"
        "brne 3f\n\t"
        "or %[rest], %[bit]\n\t"
        "adiw r30, 16\n\t"
        "rjmp 4f\n\t"
        /* moving up: -a_max */
        "3:\n\t"
        ".irp k, 0,1,2,3,4,5,6,7\n\t"
        ".if \\k < %[w2]\n\t" "lpm __tmp_reg__, Z+\n\t" "std Y+16+\\k, __tmp_reg__\n\t" ".endif\n\t"
        ".endr\n\t"
        "adiw r30, 16-%[w2]\n\t"
        "4:\n\t"
        "adiw r28, %[stride]\n\t"
        "lsl %[bit]\n\t"
        "dec %[n]\n\t"
        "breq .+2\n\t"
        "rjmp 1b\n\t"
        : "+y"(p), "+z"(a), [bit] "+r"(bit), [neg] "+r"(neg), [rest] "+r"(rest), [n] "+r"(n),
          [t] "=&r"(t), [two] "=&d"(two)
        : [w1] "n"(STOP_D1_BYTES), [w2] "n"(STOP_D2_BYTES),
          [stride] "I"(sizeof(pieces_fd_t))
        : "memory");
#else
    uint8_t j;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++, p++, bit = (uint8_t)(bit << 1)) {
        p->degree = 2;
        if (RT_FD_D1_NEGATIVE(p)) {
            neg = (uint8_t)(neg | bit);
            stop_decel(p, &decel_q40[j][1]);
        } else if (!RT_FD_D1_ZERO(p)) {
            stop_decel(p, &decel_q40[j][0]);
        } else {
            rest = (uint8_t)(rest | bit);
        }
    }
#endif
    *negative = neg;
    return rest;
}

/* The joints of bits `rest` are at rest when the stop begins: each holds there (D2 = 0).
 * Out of line, as the other rare cases of the stop loops: the loops keep fewer
 * registers. */
static __attribute__((noinline)) void stop_joints_at_rest(pieces_fd_t *p, uint8_t rest)
{
    uint8_t j, bit = 1u;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++, p++, bit = (uint8_t)(bit << 1)) {
        if (rest & bit) {
            rt_s.hold_q8[j] = fd_q8(p);
            put_low(&p->d[2], 0u, 0u, STOP_D2_BYTES);
        }
    }
    RT_CLAMP_SETPOINTS(rt_s.hold_q8);
}

/* Begin decelerating every joint from the running slot's position D0 and velocity D1
 * (Q40 per tick): a degree-2 piece D2 = -+a_max per moving joint, a joint at rest
 * holding (D2 = 0), so one pass of rt_fd_step steps them all. The running slot is not
 * copied: it leaves the queue as the stop pieces (rt_queue_keep_front, which flushes
 * the rest), its D0 and D1 stepped on in place; its D3..D5 are past degree 2, unread. */
static void begin_stop(uint8_t fault)
{
    uint8_t negative, rest;
    rt_slot_t *s = rt_queue_keep_front();
    if (s == 0) { /* no running slot (cannot happen in RUN): at rest where commanded */
        uint8_t j;
        pieces_fd_t *p;
        s = rt_queue_spare();
        p = s->joint;
        for (j = 0; j < ARMLOOP_N_JOINTS; j++, p++) {
            rt_fd_set_q8(&p->d[0], rt_in.q_des[j]);
            put_low(&p->d[1], 0u, 0u, STOP_D1_BYTES);
        }
    }
    rt_s.stop = s->joint;
    rest = stop_setup(s->joint, &negative);
    if (rest) {
        stop_joints_at_rest(s->joint, rest);
    }
    rt_s.stop_moving = (uint8_t)(ALL_JOINTS & ~rest);
    rt_s.stop_negative = negative;
    rt_s.fault_after_stop = fault;
    rt_s.fault_after_stop_joint = 0xFFu;
    rt_s.state = RT_STATE_STOPPING;
}

static void stop_now_or_latch(uint8_t fault)
{
    homing_abort(); /* a search ends holding where the joint is */
    if (rt_s.state == RT_STATE_RUN) {
        begin_stop(fault);
    } else if (rt_s.state == RT_STATE_STOPPING) {
        if (fault != RT_FAULT_NONE && rt_s.fault_after_stop == RT_FAULT_NONE) {
            rt_s.fault_after_stop = fault;
            rt_s.fault_after_stop_joint = 0xFFu;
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

static void monitor_reset(void);

static void hold_measured(void)
{
    const int32_t *q_meas = rt_in.q_meas;
    uint8_t j;
    armloop_control_reset(&rt_s.ctl, q_meas);
    for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
        rt_s.hold_q8[j] = fx_shl_wrap32(q_meas[j], 8);
    }
    RT_CLAMP_SETPOINTS(rt_s.hold_q8); /* an arm found beyond a limit is held at the limit */
    if (rt_homed != ALL_JOINTS) { /* an unhomed joint's count is no pose: held where it is */
        for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
            if (!(rt_homed & (1u << j))) {
                rt_s.hold_q8[j] = fx_shl_wrap32(q_meas[j], 8);
            }
        }
    }
    memcpy(rt_in.q_des, rt_s.hold_q8, sizeof rt_s.hold_q8);
    monitor_reset();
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
            rt_s.cut = 0;
            rt_s.state = RT_STATE_HOLD;
        } else if (rt_s.state == RT_STATE_FAULT) {
            /* after a drive fault the commanded pose is where the joint could not go:
             * hold where the arm is */
            if (rt_s.cut || rt_s.fault == RT_FAULT_TRACKING || rt_s.fault == RT_FAULT_STUCK ||
                rt_s.fault == RT_FAULT_RUNAWAY || rt_s.fault == RT_FAULT_HOMING) {
                hold_measured();
            }
            rt_s.cut = 0;
            rt_s.state = RT_STATE_HOLD;
        }
        if (rt_s.state == RT_STATE_HOLD) {
            rt_s.fault = RT_FAULT_NONE;
            rt_s.fault_joint = 0xFFu;
        }
    }
    if ((r & REQ_HOME) && rt_s.state == RT_STATE_HOLD) {
        homing_take(req_home_joints, req_home_action, rt_in.q_meas);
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
        homing_boot(rt_in.q_meas);
        hold_measured();
        rt_s.state = RT_STATE_HOLD;
        if (rt_s.reset_cause & BOARD_RESET_WATCHDOG) {
            safety_fault(RT_FAULT_WATCHDOG_RESET, 0xFFu);
        }
    }
    if (req_any) {
        take_requests();
    }
    return 1;
}

/* The e-stop input is active: latch ESTOP_INPUT holding the pose commanded this instant
 * (RT_ESTOP_LIMP: every drive cut). */
static __attribute__((noinline)) void estop_input(void)
{
    if (RT_ESTOP_LIMP) {
        rt_s.cut = ALL_JOINTS;
    }
    if (rt_s.fault != RT_FAULT_ESTOP_INPUT) {
        homing_abort();
        if (rt_s.state == RT_STATE_STOPPING) {
            rt_s.state = RT_STATE_HOLD;
        }
        rt_s.fault = RT_FAULT_NONE; /* the input overrides what was latched */
        safety_fault(RT_FAULT_ESTOP_INPUT, 0xFFu);
    }
}

/* The limit check of the joints whose count is a pose: not the unhomed ones, nor the one
 * a search moves (each replaced by a count inside its limits). */
static __attribute__((noinline)) uint8_t limit_check_known(void)
{
    int32_t m[ARMLOOP_N_JOINTS];
    uint8_t j, bad = 0;
    memcpy(m, rt_in.q_meas, sizeof m);
    for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
        if (!(rt_homed & (1u << j)) || (rt_s.state == RT_STATE_HOMING && j == rt_home_joint)) {
            m[j] = homing_inside(j);
        }
    }
    RT_LIMIT_CHECK(m, bad);
    return bad;
}

void safety_begin_tick(void)
{
    uint8_t bad, r = req_any;

    if (!rt_s.booted || r) {
        if (r == REQ_START && rt_s.booted) {
            take_start_alone();
        } else if (r == REQ_STOP && rt_s.state == RT_STATE_RUN) { /* booted: RUN */
            /* a STOP alone in RUN: straight to the stop, the STOP tick being the
             * stop's worst (take_requests would do the same) */
            req_any = 0;
            req_stop = 0;
            begin_stop(RT_FAULT_NONE);
        } else if (!boot_and_requests()) {
            return;
        }
    }
    if (rt_s.state == RT_STATE_LIMP) {
        return;
    }
    if (RT_ESTOP_ACTIVE()) {
        estop_input();
    }
    bad = 0;
    RT_LIMIT_CHECK(rt_in.q_meas, bad);
    if (bad && (rt_homed != ALL_JOINTS || rt_s.state == RT_STATE_HOMING)) {
        bad = limit_check_known();
    }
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
        RT_CLAMP_SETPOINTS(rt_in.q_des); /* the tick clamps it too: the hold is that pose */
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
    begin_stop(RT_FAULT_UNDERRUN);
}

/* The joints of bits `rest` (maybe none) came to rest this tick at in->q_des: they hold
 * there from now on, their pieces made to hold if others still move; with none moving,
 * HOLD. Out of line: the check loop runs every STOPPING tick, this once or a few times
 * per stop. */
static __attribute__((noinline)) void stop_joints_rest(armloop_inputs_t *in, uint8_t rest)
{
    uint8_t j, bit = 1u, moving = (uint8_t)(rt_s.stop_moving & ~rest);
    pieces_fd_t *p = rt_s.stop;
    rt_s.stop_moving = moving;
    RT_CLAMP_SETPOINTS(in->q_des); /* the tick clamps it too: the holds are those poses */
    for (j = 0; j < ARMLOOP_N_JOINTS; j++, p++, bit = (uint8_t)(bit << 1)) {
        if (rest & bit) {
            rt_s.hold_q8[j] = in->q_des[j];
            if (moving) {
                stop_piece_hold(p, in->q_des[j]);
            }
        }
    }
    if (moving == 0) {
        rt_s.state = RT_STATE_HOLD;
        if (rt_s.fault_after_stop != RT_FAULT_NONE) {
            safety_fault(rt_s.fault_after_stop, rt_s.fault_after_stop_joint);
            rt_s.fault_after_stop = RT_FAULT_NONE;
            memcpy(rt_s.hold_q8, in->q_des, sizeof rt_s.hold_q8);
        }
    }
}

void safety_stop_step(armloop_inputs_t *in)
{
    uint8_t j, bit = 1u, moving, negative, rest = 0u;
    pieces_fd_t *p = rt_s.stop;
    /* every joint: a moving one decelerates, one at rest outputs its hold_q8 */
    rt_fd_step(p, in);
    moving = rt_s.stop_moving;
    negative = rt_s.stop_negative;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++, p++, bit = (uint8_t)(bit << 1)) {
        /* at rest once the velocity reaches zero or changes sign: a joint that moved
         * toward negative once D1 >= 0, the other once D1 <= 0 */
        if (moving & bit) {
            if (negative & bit) {
                if (!RT_FD_D1_NEGATIVE(p)) {
                    rest = (uint8_t)(rest | bit);
                }
            } else if (RT_FD_D1_NEGATIVE(p) || RT_FD_D1_ZERO(p)) {
                rest = (uint8_t)(rest | bit);
            }
        }
    }
    if (rest || moving == 0) { /* none moving: a stop begun with every joint at rest */
        stop_joints_rest(in, rest);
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

void safety_cut_joints(armloop_outputs_t *out)
{
    uint8_t j, bit = 1u;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++, bit = (uint8_t)(bit << 1)) {
        if (rt_s.cut & bit) {
            out->duty[j] = 0;
            out->torque[j] = 0;
        }
    }
}

/* ---- the drive watch (codegen/monitor.py) ---- */

static const rt_monitor_joint_t monitor_c[ARMLOOP_N_JOINTS] BOARD_ROM = RT_MONITOR_JOINTS;
#define MON_U16(j, field) ((uint16_t)board_rom_read_u16(&monitor_c[j].field))
#define MON_I32(j, field) ((int32_t)board_rom_read_u32(&monitor_c[j].field))
static uint16_t mon_track[ARMLOOP_N_JOINTS]; /* ticks in a row beyond the error bound */
static uint16_t mon_sat[ARMLOOP_N_JOINTS];   /* ticks at the torque limit without motion */
static int32_t mon_anchor[ARMLOOP_N_JOINTS]; /* position where that run began, counts */
static int32_t mon_prev[ARMLOOP_N_JOINTS];   /* last tick's measured position, counts */
static uint8_t mon_run[ARMLOOP_N_JOINTS];    /* ticks moving against the torque, no tick with it */

static void monitor_reset(void)
{
    memset(mon_track, 0, sizeof mon_track);
    memset(mon_sat, 0, sizeof mon_sat);
    memset(mon_run, 0, sizeof mon_run);
    memcpy(mon_prev, rt_in.q_meas, sizeof mon_prev);
}

/* TRACKING on joint j: a controlled stop in RUN, else latched at once (holding). */
static __attribute__((noinline)) void tracking_fault(uint8_t j)
{
    if (rt_s.state == RT_STATE_RUN) {
        begin_stop(RT_FAULT_TRACKING);
        rt_s.fault_after_stop_joint = j;
    } else if (rt_s.state == RT_STATE_STOPPING) {
        if (rt_s.fault_after_stop == RT_FAULT_NONE) {
            rt_s.fault_after_stop = RT_FAULT_TRACKING;
            rt_s.fault_after_stop_joint = j;
        }
    } else {
        safety_fault(RT_FAULT_TRACKING, j);
    }
}

/* STUCK or RUNAWAY on joint j: its on_drive_fault reaction, every joint holding. */
static __attribute__((noinline)) void drive_fault(uint8_t code, uint8_t j)
{
    if (board_rom_read_u8(&monitor_c[j].limp)) {
        rt_s.cut = (uint8_t)(rt_s.cut | (1u << j));
    }
    if (rt_s.state == RT_STATE_STOPPING) {
        rt_s.state = RT_STATE_HOLD; /* the pose commanded this instant is held */
    }
    safety_fault(code, j);
}

void safety_shift_joint(uint8_t j, int32_t d)
{
    int32_t d8 = fx_shl_wrap32(d, 8);
    rt_s.ctl.prev[j] = fx_add_wrap32(rt_s.ctl.prev[j], d);
    rt_s.hold_q8[j] = fx_add_wrap32(rt_s.hold_q8[j], d8);
    rt_in.q_des[j] = fx_add_wrap32(rt_in.q_des[j], d8);
    mon_prev[j] = fx_add_wrap32(mon_prev[j], d);
    mon_anchor[j] = fx_add_wrap32(mon_anchor[j], d);
}

/* Joint j's three watches this tick (q its count, t its torque); its constants (those of
 * monitor_c) as arguments: inlined into safety_monitor once per joint with constants
 * (RT_MONITOR_ALL), so they are immediates and the joint's variables fixed addresses. */
static inline __attribute__((always_inline)) void monitor_joint(
    uint8_t j, int32_t q, int32_t t, int32_t err, int32_t lim, int32_t push, uint16_t track,
    uint16_t stuck)
{
    int32_t e = fx_sub_wrap32(rt_in.q_des[j], fx_shl_wrap32(q, 8));
    /* |e| > err, err within 0..2^31-1 */
    if (e > err || e < -err) {
        /* the last count is read only here, where the run needs the motion */
        int32_t dq = fx_sub_wrap32(q, mon_prev[j]);
        mon_prev[j] = q;
        /* a quarter of the torque pushes to close the error, the joint moves the other
         * way; a tick without a count (a runaway slower than a count a tick) keeps the
         * run, a tick moving with the torque or not pushing ends it */
        if ((e > 0 && t >= push) || (e < 0 && t <= -push)) {
            if (e > 0 ? dq < 0 : dq > 0) {
                if (++mon_run[j] >= RT_RUNAWAY_TICKS) {
                    mon_run[j] = 0;
                    mon_track[j] = 0;
                    mon_sat[j] = 0;
                    drive_fault(RT_FAULT_RUNAWAY, j);
                    return;
                }
            } else if (dq != 0) {
                mon_run[j] = 0;
            }
        } else {
            mon_run[j] = 0;
        }
        if (++mon_track[j] >= track) {
            mon_track[j] = 0;
            tracking_fault(j);
        }
    } else {
        mon_prev[j] = q;
        mon_track[j] = 0;
        mon_run[j] = 0;
    }
    if (t >= lim || t <= -lim) {
        int32_t moved = fx_sub_wrap32(q, mon_anchor[j]);
        if (mon_sat[j] == 0 || moved > 1 || moved < -1) {
            mon_anchor[j] = q;
            mon_sat[j] = 1;
        } else if (++mon_sat[j] >= stuck) {
            mon_sat[j] = 0;
            drive_fault(RT_FAULT_STUCK, j);
        }
    } else {
        mon_sat[j] = 0;
    }
}

/* The state is read again for every joint: a fault of an earlier joint ends HOMING. */
#define MON_JOINT(j, err, lim, push, track, stuck)                                        \
    if (rt_s.state == RT_STATE_HOMING && (j) == rt_home_joint) {                          \
        mon_prev[j] = rt_in.q_meas[j]; /* the search's own watch: homing_watch */         \
    } else {                                                                              \
        monitor_joint((j), rt_in.q_meas[j], torque[j], (err), (lim), (push), (track),     \
                      (stuck));                                                           \
    }

void safety_monitor(const int32_t *torque)
{
    if (rt_s.state == RT_STATE_LIMP) {
        return;
    }
    RT_MONITOR_ALL(MON_JOINT)
    if (rt_s.state == RT_STATE_HOMING) {
        homing_watch(rt_in.q_meas);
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
    rt_s.fault_after_stop_joint = 0xFFu;
    rt_s.reset_cause = reset_cause;
}

/* ---- commands from the main loop ---- */

uint8_t rt_cmd_start(void)
{
    uint8_t r = RT_OK;
    BOARD_ATOMIC
    {
        rt_slot_t *s;
        if (rt_s.state != RT_STATE_HOLD) {
            r = RT_BAD_STATE;
        } else if (rt_homed != ALL_JOINTS) {
            r = RT_UNHOMED;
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
    BOARD_ATOMIC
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
    BOARD_ATOMIC
    {
        st = rt_s.state;
        fault = rt_s.fault;
    }
    if (st == RT_STATE_LIMP ? code != RT_FAULT_NONE : (st != RT_STATE_FAULT || code != fault)) {
        return RT_BAD_STATE;
    }
    if (RT_ESTOP_ACTIVE()) {
        return RT_BAD_STATE; /* the e-stop input is still pressed */
    }
    post(&req_clear, REQ_CLEAR);
    return RT_OK;
}

uint8_t rt_cmd_home(uint8_t joints, uint8_t action)
{
    uint8_t j, r = RT_OK;
    if (joints == 0u || (joints & (uint8_t)~ALL_JOINTS) || action > 1u) {
        return RT_NO_HOMING;
    }
    for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
        if ((joints & (1u << j)) && !homing_can(j, action)) {
            return RT_NO_HOMING;
        }
    }
    BOARD_ATOMIC
    {
        if (rt_s.state != RT_STATE_HOLD) {
            r = RT_BAD_STATE;
        } else {
            req_home_joints = joints;
            req_home_action = action;
            req_any = (uint8_t)(req_any | REQ_HOME);
        }
    }
    return r;
}

void rt_cmd_link_lost(void)
{
    post(&req_link_lost, REQ_LINK_LOST);
}
