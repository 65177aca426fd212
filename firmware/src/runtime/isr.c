/* The control tick, at the model's rate: the board's tick timer calls rt_tick (on the
 * AVR, Timer1 compare A: src/avr/isr_vector.c; natively, the board program's clock).
 *
 *   sensors -> piece evaluation (rt_fd_step) -> control step -> actuators
 *
 * The sensors are read with interrupts off (one consistent snapshot); then the
 * tick's own interrupt is masked and interrupts are re-enabled, so the encoders'
 * pin changes, the ADC and the UART are served during the computation and no edge
 * or byte waits for a whole tick. The actuators are written and the exit stamp
 * taken with interrupts off; the overrun and cycle bookkeeping run with them on;
 * the tick's interrupt is unmasked with them off again, just before the return.
 * A tick still running when the next is due is an overrun: counted, and the late
 * tick runs as soon as this one returns.
 *
 * Timing: the board's cycle stamp at entry and at exit gives the tick's cycles on the
 * chip (board_stamp: Timer1 counts on the AVR, counted from the compare match, so
 * interrupt latency is included). The board interface is board.h. */
#include "fd_step.h"
#include "hal.h"
#include "pieces.h"
#include "queue.h"
#include "runtime.h"
#include "safety.h"

/* -DRT_PROFILE: simavr spans 2..5 around the stages of the tick (benches only). */
#ifdef RT_PROFILE
#define RT_MARK_BEGIN(id) board_mark_begin(id)
#define RT_MARK_END(id) board_mark_end(id)
#else
#define RT_MARK_BEGIN(id) ((void)0)
#define RT_MARK_END(id) ((void)0)
#endif

volatile uint32_t rt_tick_count;
/* The tick's timer counts (cycles = counts << BOARD_STAMP_SHIFT, for the status): 16 bits
 * when a tick and one wrap fit them, so the tick's bookkeeping is 16-bit. */
#if 2UL * (ARMLOOP_TIMER1_TOP + 1UL) <= 65536UL
typedef uint16_t rt_counts_t;
#else
typedef uint32_t rt_counts_t;
#endif
static volatile rt_counts_t isr_counts_last;
static volatile rt_counts_t isr_counts_worst;

armloop_inputs_t rt_in;
static armloop_outputs_t out;

/* One tick of the running slot's pieces for every joint (fd_step.h), then its end. Not
 * inlined: the pass's registers (r2..r9, Y) are saved here, with interrupts on, not in
 * rt_tick's prologue, which runs with them off (a pin change waits for it). */
static __attribute__((noinline)) void run_pieces(void)
{
    rt_slot_t *s = rt_s.run_slot;
    if (s == 0) { /* cannot happen in RUN; hold rather than trust it */
        safety_fault(RT_FAULT_UNDERRUN, 0xFFu);
        return;
    }
    rt_fd_step(s->joint, &rt_in);
    if (--rt_s.piece_left == 0) {
        safety_piece_done();
    }
}

void rt_tick(void)
{
    uint16_t t0 = board_stamp();
    uint16_t t1;
    uint8_t f0, f1, j;

    HAL_READ_SENSORS(rt_in.q_meas);
    board_tick_irq_off();
    board_irq_on();

    rt_tick_count++;
    RT_MARK_BEGIN(2);
    safety_begin_tick();
    RT_MARK_END(2);
    RT_MARK_BEGIN(3);

    switch (rt_s.state) {
    case RT_STATE_RUN:
        run_pieces();
        break;
    case RT_STATE_STOPPING:
        safety_stop_step(&rt_in);
        break;
    case RT_STATE_HOMING:
        homing_step(rt_in.q_meas);
        break;
    default:
        break;
    }
    /* rt_in.q_des is the commanded position of this tick (the status' setpoint_q8) */
    if (rt_s.state == RT_STATE_RUN || rt_s.state == RT_STATE_STOPPING) {
        RT_CLAMP_SETPOINTS(rt_in.q_des);
        RT_CLAMP_VELOCITIES(rt_in.qd_des); /* the feedforward's: within the envelope */
        rt_in.mode = ARMLOOP_MODE_TRACK;
        rt_in.ff = ARMLOOP_FF_GRAVITY | ARMLOOP_FF_DYNAMICS;
    } else {
        /* HOLD, FAULT, LIMP, HOMING (and a RUN/STOPPING that just ended): the held pose; word
         * copies, cheaper than memcpy's and memset's byte loops */
        for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
            rt_in.q_des[j] = rt_s.hold_q8[j];
            rt_in.qd_des[j] = 0;
            rt_in.qdd_des[j] = 0;
        }
        rt_in.mode = rt_s.state == RT_STATE_LIMP ? ARMLOOP_MODE_LIMP : ARMLOOP_MODE_HOLD;
        rt_in.ff = ARMLOOP_FF_GRAVITY;
    }
    RT_MARK_END(3);

    RT_MARK_BEGIN(4);
    armloop_control_step(&rt_s.ctl, &rt_in, &out);
    RT_MARK_END(4);
    RT_MARK_BEGIN(5);
    safety_limit_outputs(&out);

    board_irq_off();
    HAL_WRITE_ACTUATORS(out.duty);
    /* the drive watch after the write (no delay to the actuators), before the exit stamp
     * (its cycles are the tick's), with interrupts on */
    board_irq_on();
    safety_monitor(out.torque);
    board_irq_off();

    /* Exit stamp; a compare match between the reads would pair a pre-wrap count
     * with a set flag, so read the count again when the flag changed. */
    f0 = board_tick_pending();
    t1 = board_stamp();
    f1 = board_tick_pending();
    if (f1 != f0) {
        t1 = board_stamp();
    }
    /* The bookkeeping with interrupts on (the tick's own still masked), so the
     * encoders' pin changes wait only for the actuator writes and the epilogue. */
    board_irq_on();
    safety_overrun(f1 != 0);
    {
        rt_counts_t c = (rt_counts_t)((rt_counts_t)t1 - t0); /* wraps back with the period */
        if (f1) {
            c = (rt_counts_t)(c + ARMLOOP_TIMER1_TOP + 1u);
        }
        isr_counts_last = c;
        if (c > isr_counts_worst) {
            isr_counts_worst = c;
        }
    }
    board_irq_off();
    board_tick_irq_on();
    RT_MARK_END(5);
}

void rt_get_status(rt_status_t *st)
{
    uint8_t j;
    rt_counts_t last, worst;
    board_irq_t sreg = board_irq_save();
    board_irq_off();
    st->tick = rt_tick_count;
    st->traj_next = 0;
    if (rt_s.state == RT_STATE_RUN) {
        const rt_slot_t *s = rt_s.run_slot; /* the queue's front in RUN */
        if (s) {
            st->traj_next = s->start_tick + (uint16_t)(s->ticks - rt_s.piece_left);
        }
    }
    last = isr_counts_last;
    worst = isr_counts_worst;
    st->overruns = rt_s.overruns;
    st->state = rt_s.state;
    st->fault = rt_s.fault;
    st->fault_joint = rt_s.fault_joint;
    st->queue_used = rt_queue_used();
    st->reset_cause = rt_s.reset_cause;
    st->encoder_errors = hal_encoder_errors;
    st->homed = rt_homed;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
        st->setpoint_q8[j] = rt_in.q_des[j];
        st->q_meas[j] = rt_in.q_meas[j];
        st->duty[j] = out.duty[j];
        st->torque[j] = out.torque[j];
    }
    board_irq_restore(sreg);
    /* counts to cycles with interrupts on: the encoders' pin changes wait for the copy only */
    st->isr_cycles_last = (uint32_t)last << BOARD_STAMP_SHIFT;
    st->isr_cycles_worst = (uint32_t)worst << BOARD_STAMP_SHIFT;
}

void rt_reset_worst(void)
{
    board_irq_t sreg = board_irq_save();
    board_irq_off();
    isr_counts_worst = 0;
    board_irq_restore(sreg);
}
