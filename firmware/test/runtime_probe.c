/* Test link hook for the runtime on simavr (hil/runtime_sim.py): stands in for the
 * link layer through rt_link_init/rt_link_poll, drives a scenario and reports over
 * UART0 (1 Mbaud, polled, main loop only).
 *
 * Build options (-D):
 *   PROBE_TICKS n      ticks to run before the final report (then GPIOR2 = 0)
 *   PROBE_MOVE         queue the pieces of gen/probe_move.inc and START when the
 *                      queue is full or every piece is in; keep it fed
 *   PROBE_TRACE        one 'T' record per tick seen: tick, setpoint of every joint
 *   PROBE_STOP_AT t    call rt_cmd_stop() at tick t
 *   PROBE_ESTOP_AT t   call rt_cmd_estop() at tick t
 *   PROBE_LIMP_AT t    call rt_cmd_limp(RT_LIMP_CONFIRM) at tick t
 *   PROBE_NO_LAST      queue the move without its LAST flag (underrun at its end)
 *   PROBE_HOME_AT t    call rt_cmd_home(PROBE_HOME_JOINTS, PROBE_HOME_ACTION) at tick t
 *                      (a move then starts only once the board is back in HOLD, homed)
 *
 * Records: 'T' u32 tick, u8 state, u32 traj_next, i32 setpoint_q8[n];
 * 'S' status (see write_status);
 * 'R' u8 start result; 'H' u8 home result; 'E' end. Little-endian. */
#include <stdint.h>
#include <string.h>

#include <avr/io.h>
#include <avr/pgmspace.h>

#include "pieces.h"
#include "probe_io.h"
#include "queue.h"
#include "runtime.h"

#ifndef PROBE_TICKS
#define PROBE_TICKS 50
#endif
#ifdef PROBE_HOME_AT
#define HOME_DONE(st) ((st).tick > PROBE_HOME_AT + 1u && (st).homed == (1u << ARMLOOP_N_JOINTS) - 1u)
#else
#define HOME_DONE(st) 1
#endif

static void write_status(const rt_status_t *st)
{
    tx('S');
    tx_bytes(&st->tick, 4);
    tx_bytes(&st->isr_cycles_last, 4);
    tx_bytes(&st->isr_cycles_worst, 4);
    tx_bytes(&st->overruns, 2);
    tx(st->state);
    tx(st->fault);
    tx(st->fault_joint);
    tx(st->queue_used);
    tx(st->reset_cause);
    tx(st->encoder_errors);
    tx_bytes(st->setpoint_q8, sizeof st->setpoint_q8);
    tx_bytes(st->q_meas, sizeof st->q_meas);
    tx_bytes(st->duty, sizeof st->duty);
    tx_bytes(st->torque, sizeof st->torque);
}

#ifdef PROBE_MOVE
typedef struct {
    uint32_t start_tick;
    uint16_t ticks;
    uint8_t degree;
    uint8_t flags;
    int64_t d[ARMLOOP_N_JOINTS][PIECES_MAX_DEGREE + 1];
} probe_piece_t;
#include "probe_move.inc" /* static const probe_piece_t probe_pieces[] PROGMEM */
#define PROBE_N_PIECES (sizeof probe_pieces / sizeof probe_pieces[0])
static uint16_t next_piece;
static uint8_t started;

static void feed(void)
{
    rt_slot_t *s;
    while (next_piece < PROBE_N_PIECES && (s = rt_queue_back()) != 0) {
        static probe_piece_t p;
        uint8_t j;
        memcpy_P(&p, &probe_pieces[next_piece], sizeof p);
        for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
            pieces_fd_load(&s->joint[j], p.d[j], p.degree);
        }
        s->start_tick = p.start_tick;
        s->ticks = p.ticks;
#ifdef PROBE_NO_LAST
        s->flags = 0; /* the move never ends at rest: an underrun follows */
#else
        s->flags = p.flags;
#endif
        rt_queue_commit();
        next_piece++;
    }
}
#endif

void rt_link_init(void)
{
    probe_uart_init();
}

void rt_link_poll(void)
{
    static uint32_t seen;
    static rt_status_t st;
    rt_get_status(&st);
    if (st.tick == seen) {
        return;
    }
    seen = st.tick;
#ifdef PROBE_HOME_AT
    if (st.tick == PROBE_HOME_AT) {
        tx('H');
        tx(rt_cmd_home(PROBE_HOME_JOINTS, PROBE_HOME_ACTION));
    }
#endif
#ifdef PROBE_MOVE
    feed();
    if (!started && st.state == RT_STATE_HOLD && HOME_DONE(st) &&
        (next_piece == PROBE_N_PIECES || rt_queue_free() == 0)) {
        tx('R');
        tx(rt_cmd_start());
        started = 1;
    }
#endif
#ifdef PROBE_STOP_AT
    if (st.tick == PROBE_STOP_AT) {
        rt_cmd_stop();
    }
#endif
#ifdef PROBE_ESTOP_AT
    if (st.tick == PROBE_ESTOP_AT) {
        rt_cmd_estop();
    }
#endif
#ifdef PROBE_LIMP_AT
    if (st.tick == PROBE_LIMP_AT) {
        rt_cmd_limp(RT_LIMP_CONFIRM);
    }
#endif
#ifdef PROBE_TRACE
    tx('T');
    tx_bytes(&st.tick, 4);
    tx(st.state);
    tx_bytes(&st.traj_next, 4);
    tx_bytes(st.setpoint_q8, sizeof st.setpoint_q8);
#endif
    if (st.tick >= PROBE_TICKS) {
        write_status(&st);
        probe_finish();
    }
}
