/* The board's side of the link protocol: see linklayer.h and docs/protocol.md. */
#include "linklayer.h"

#include <string.h>

#include "envelope.h"
#include "frame.h"
#include "pieces.h"
#include "queue.h"
#include "runtime.h"
#include "uart.h"

#if defined(__AVR__)
#include <avr/eeprom.h>
#include <avr/pgmspace.h>
#include <util/atomic.h>

#include "timer.h"
#define LINK_HASH_BYTE(p) pgm_read_byte(p)
#else
#ifndef PROGMEM
#define PROGMEM
#endif
#define LINK_HASH_BYTE(p) (*(p))
#endif

#define SEQ_NONE 0xFFFFFFFFUL
/* A block the control tick cannot interrupt (natively one thread: the tick runs between
 * passes of the main loop). */
#if defined(__AVR__)
#define LINK_ATOMIC ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
#else
#define LINK_ATOMIC
#endif
/* Wire bytes of a frame with a payload of n bytes (COBS adds one, then the delimiter). */
#define WIRE_OF(n) (LINK_MIN_FRAME + (n) + 2u)
#define ACK_WIRE WIRE_OF(LINK_ACK_SIZE) /* an ACK frame on the wire */
/* Room the answers to one received frame may need: PIL_RESULT + ACK for a PIL_STEP; an
 * ACK and a NAK for any other (a check's end: its ACK and the NAK(GAP) of a frame the
 * hold had no room for). */
#define ANSWER_ROOM (LINK_MAX_WIRE + ACK_WIRE)
#define SHORT_ANSWER_ROOM (ACK_WIRE + WIRE_OF(LINK_NAK_SIZE))
/* Poll results of the piece handler: the frame is not consumed (NAK QUEUE_FULL); the
 * frame's joints are being checked (its ACK follows when the check ends). */
#define PIECE_NO_SLOT 0xFFu
#define PIECE_CHECKING 0xFEu

/* Control rate in mHz from Timer1's exact setting (the model's rate, rounded). */
#define LINK_RATE_MHZ                                                                     \
    ((uint32_t)((2000ULL * ARMLOOP_F_CPU /                                                \
                     ((unsigned long long)ARMLOOP_TIMER1_PRESCALER * (ARMLOOP_TIMER1_TOP + 1ULL)) + \
                 1ULL) / 2ULL))

static const char model_hash_hex[] PROGMEM = ARMLOOP_MODEL_HASH;
static const uint8_t protocol_hash[LINK_PROTOCOL_HASH_BYTES] PROGMEM = LINK_PROTOCOL_HASH_INIT;

static link_decoder_t dec;
static uint8_t msg[LINK_MAX_PAYLOAD];
static rt_status_t st;              /* the last status read */
static uint16_t tx_seq;             /* board frames sent */
static uint32_t boot_id;

/* session */
static uint8_t session_open;
static uint16_t session_id;
static uint16_t expected;      /* next sequence number */
static uint8_t last_status;    /* ACK status of expected - 1 */
static uint8_t gap_naked;      /* NAK(GAP) already sent for this value of expected */
static uint8_t hello_pending;  /* BANNER waits until the runtime took the stop */
static uint32_t hello_tick;
static uint8_t link_lost;
static uint32_t last_rx, last_tx; /* link clock of the last good frame in / frame out */

/* piece assembly in the slot at the queue's tail */
static rt_slot_t *asm_slot;
static uint8_t asm_next;       /* next joint expected; 0: no slot open */
static uint8_t asm_degree;
static uint8_t asm_continues;  /* the slot continues the previous piece (envelope) */
static uint8_t have_prev;      /* a committed piece that was not LAST */
static uint32_t prev_end;      /* its start_tick + ticks */
/* the envelope check of a PIECE frame in progress (frame `expected`, its joints
 * chk_first .. + chk_count): its ACK waits for the result */
static uint8_t checking;
static uint8_t chk_told;       /* ACK(CHECKING) sent for it */
static uint8_t chk_first, chk_count;
static uint8_t chk_dropped;    /* a later frame was dropped during the check */

/* Sequenced frames that arrive while a piece is checked wait here, in order, instead of
 * being dropped: LINK_HOLD_FRAMES from the build (codegen/firmware_build.py, hold_frames:
 * the frames the host's window can have in flight behind the one being checked, as the
 * board's RAM allows). A frame the hold has no room for is dropped, and one NAK(GAP) when
 * the check ends sends the host back to it. Unsequenced frames (ESTOP, HEARTBEAT, HELLO)
 * are still taken at once. */
#ifndef LINK_HOLD_FRAMES
#define LINK_HOLD_FRAMES 0
#endif
#if LINK_HOLD_FRAMES > 0
typedef struct {
    uint8_t type, flags, len;
    uint16_t seq;
    uint8_t payload[LINK_MAX_PAYLOAD];
} held_frame_t;
static held_frame_t held[LINK_HOLD_FRAMES];
static uint8_t held_first;
#endif
static uint8_t held_count;
/* A decoded frame waits in the decoder for room in the transmit ring for its answers (no
 * byte is read meanwhile: the next one would overwrite it). */
static uint8_t rx_pending;

/* reports */
static uint16_t joints_period = (uint16_t)LINK_JOINTS_PERIOD_DEFAULT;
static uint16_t status_period = (uint16_t)LINK_STATUS_PERIOD_DEFAULT;
static uint32_t joints_at, status_at, seen_tick;
static uint8_t reported_fault;
/* credits: the count the host was last told (in any frame that carries it), and the tick
 * of that frame */
static uint8_t credits_told;
static uint32_t credits_told_at;
static uint16_t n_gaps, n_dups, n_bad_message, n_underruns;

#if LINK_PIL_SUPPORTED
static armloop_state_t pil_state;
static uint32_t pil_seq = SEQ_NONE;
static uint8_t pil_result[LINK_PIL_RESULT_SIZE + LINK_PIL_RESULT_ITEM_SIZE * LINK_PIL_OUTPUTS];
#endif

/* ----------------------------------------------------------------------------- bytes */

static void put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

static void put32(uint8_t *p, uint32_t v)
{
    put16(p, (uint16_t)v);
    put16(p + 2, (uint16_t)(v >> 16));
}

static uint16_t get16(const uint8_t *p)
{
    return (uint16_t)(p[0] | (uint16_t)p[1] << 8);
}

static uint32_t get32(const uint8_t *p)
{
    return (uint32_t)get16(p) | (uint32_t)get16(p + 2) << 16;
}

static uint8_t hex_nibble(char c)
{
    return (uint8_t)(c <= '9' ? c - '0' : (c | 0x20) - 'a' + 10);
}

/* ----------------------------------------------------------------------------- sending */

/* Encode and queue one board frame; 0 (nothing sent) when the ring has no room. */
static uint8_t send(uint8_t type, const uint8_t *payload, uint8_t len)
{
    uint8_t wire[LINK_MAX_WIRE]; /* on the stack: static RAM is the queue's */
    size_t n = link_frame_encode(type, 0, (uint16_t)(tx_seq + 1u), payload, len, wire,
                                 sizeof wire);
    if (n == 0 || !uart_write(wire, (uint8_t)n)) {
        return 0;
    }
    tx_seq++;
    last_tx = link_platform_clock();
    return 1;
}

static uint8_t credits(void)
{
    uint8_t free = rt_queue_free();
    return (uint8_t)(asm_next != 0 && free > 0 ? free - 1u : free);
}

static uint32_t tick_now(void)
{
    uint32_t t;
#if defined(__AVR__)
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = rt_tick_count; }
#else
    t = rt_tick_count;
#endif
    return t;
}

/* A frame carrying credits c went out. */
static void told(uint8_t c)
{
    credits_told = c;
    credits_told_at = tick_now();
}

static uint8_t state_now(void)
{
    rt_get_status(&st);
    return st.state;
}

static void send_ack(uint16_t seq, uint8_t status)
{
    uint8_t c = credits();
    put16(msg + LINK_ACK_AT_SEQ, seq);
    msg[LINK_ACK_AT_CREDITS] = c;
    msg[LINK_ACK_AT_STATUS] = status;
    msg[LINK_ACK_AT_STATE] = state_now();
    if (send(LINK_MSG_ACK, msg, LINK_ACK_SIZE)) {
        told(c);
    }
}

static void send_nak(uint16_t want, uint8_t reason)
{
    uint8_t c = credits();
    put16(msg + LINK_NAK_AT_EXPECTED, want);
    msg[LINK_NAK_AT_REASON] = reason;
    msg[LINK_NAK_AT_CREDITS] = c;
    if (send(LINK_MSG_NAK, msg, LINK_NAK_SIZE)) {
        told(c);
    }
}

static uint8_t send_banner(void)
{
    uint8_t i;
    put16(msg + LINK_BANNER_AT_VERSION, LINK_PROTOCOL_VERSION);
    put16(msg + LINK_BANNER_AT_SESSION, session_id);
    put32(msg + LINK_BANNER_AT_BOOT_ID, boot_id);
    for (i = 0; i < LINK_MODEL_HASH_BYTES; i++) {
        msg[LINK_BANNER_AT_MODEL_HASH + i] =
            (uint8_t)(hex_nibble((char)LINK_HASH_BYTE(&model_hash_hex[2 * i])) << 4 |
                      hex_nibble((char)LINK_HASH_BYTE(&model_hash_hex[2 * i + 1])));
    }
    put16(msg + LINK_BANNER_AT_BOARD, LINK_BOARD_KIND);
    put32(msg + LINK_BANNER_AT_RATE_MHZ, LINK_RATE_MHZ);
    msg[LINK_BANNER_AT_N_JOINTS] = ARMLOOP_N_JOINTS;
    msg[LINK_BANNER_AT_QUEUE_DEPTH] = RT_QUEUE_DEPTH;
    msg[LINK_BANNER_AT_MAX_PAYLOAD] = LINK_MAX_PAYLOAD;
    msg[LINK_BANNER_AT_STATE] = state_now();
    msg[LINK_BANNER_AT_RESET_CAUSE] = st.reset_cause;
    for (i = 0; i < LINK_PROTOCOL_HASH_BYTES; i++) {
        msg[LINK_BANNER_AT_PROTOCOL_HASH + i] = LINK_HASH_BYTE(&protocol_hash[i]);
    }
    if (!send(LINK_MSG_BANNER, msg, LINK_BANNER_SIZE)) {
        return 0;
    }
    told(RT_QUEUE_DEPTH); /* the host takes the queue depth as its credits */
    return 1;
}

/* Commanded torque as +-32767 of the joint's limit (main loop: division allowed). */
static int16_t effort(int32_t torque, int32_t limit)
{
    int32_t e;
    while (limit > 0x7FFF) {
        limit >>= 1;
        torque >>= 1;
    }
    if (limit <= 0) {
        return 0;
    }
    e = torque * 32767L / limit;
    return (int16_t)(e > 32767L ? 32767L : (e < -32767L ? -32767L : e));
}

static const int32_t torque_limit[ARMLOOP_N_JOINTS] PROGMEM = ARMLOOP_TORQUE_LIMIT;

static uint8_t send_joints(void)
{
    uint8_t first = 0;
    /* all frames or none, so a report is never half sent */
    uint8_t frames = (uint8_t)((ARMLOOP_N_JOINTS + LINK_JOINTS_MAX_ITEMS - 1u) /
                               LINK_JOINTS_MAX_ITEMS);
    if (uart_tx_free() < (uint8_t)(frames * WIRE_OF(LINK_JOINTS_SIZE + LINK_JOINTS_ITEM_SIZE *
                                                     LINK_JOINTS_MAX_ITEMS))) {
        return 0;
    }
    while (first < ARMLOOP_N_JOINTS) {
        uint8_t left = (uint8_t)(ARMLOOP_N_JOINTS - first);
        uint8_t count = left > LINK_JOINTS_MAX_ITEMS ? LINK_JOINTS_MAX_ITEMS : left;
        uint8_t j;
        put32(msg + LINK_JOINTS_AT_TICK, st.tick);
        msg[LINK_JOINTS_AT_JOINT_FIRST] = first;
        msg[LINK_JOINTS_AT_COUNT] = count;
        for (j = 0; j < count; j++) {
            uint8_t *p = msg + LINK_JOINTS_SIZE + LINK_JOINTS_ITEM_SIZE * j;
            int32_t lim;
#if defined(__AVR__)
            memcpy_P(&lim, &torque_limit[first + j], sizeof lim);
#else
            lim = torque_limit[first + j];
#endif
            put32(p + LINK_JOINTS_ITEM_AT_Q, (uint32_t)st.q_meas[first + j] << 8);
            put32(p + LINK_JOINTS_ITEM_AT_Q_DES, (uint32_t)st.setpoint_q8[first + j]);
            put16(p + LINK_JOINTS_ITEM_AT_EFFORT, (uint16_t)effort(st.torque[first + j], lim));
        }
        send(LINK_MSG_JOINTS, msg, (uint8_t)(LINK_JOINTS_SIZE + LINK_JOINTS_ITEM_SIZE * count));
        first = (uint8_t)(first + count);
    }
    return 1;
}

static uint8_t send_status(void)
{
    const uint32_t *c = dec.counts;
    uint8_t cr = credits();
    put32(msg + LINK_STATUS_AT_TICK, st.tick);
    msg[LINK_STATUS_AT_STATE] = st.state;
    msg[LINK_STATUS_AT_FAULT] = st.fault;
    msg[LINK_STATUS_AT_QUEUE_USED] = st.queue_used;
    msg[LINK_STATUS_AT_CREDITS] = cr;
    put16(msg + LINK_STATUS_AT_OVERRUNS, st.overruns);
    put16(msg + LINK_STATUS_AT_ISR_WORST_CYCLES,
          (uint16_t)(st.isr_cycles_worst > 0xFFFFu ? 0xFFFFu : st.isr_cycles_worst));
    put16(msg + LINK_STATUS_AT_UNDERRUNS, n_underruns);
    put16(msg + LINK_STATUS_AT_RX_OK, (uint16_t)c[LINK_OK]);
    put16(msg + LINK_STATUS_AT_RX_BAD_COBS, (uint16_t)c[LINK_BAD_COBS]);
    put16(msg + LINK_STATUS_AT_RX_BAD_CRC, (uint16_t)c[LINK_BAD_CRC]);
    put16(msg + LINK_STATUS_AT_RX_TOO_LONG, (uint16_t)c[LINK_TOO_LONG]);
    put16(msg + LINK_STATUS_AT_RX_TOO_SHORT, (uint16_t)c[LINK_TOO_SHORT]);
    put16(msg + LINK_STATUS_AT_RX_GAPS, n_gaps);
    put16(msg + LINK_STATUS_AT_RX_DUPS, n_dups);
    put16(msg + LINK_STATUS_AT_RX_BAD_MESSAGE, n_bad_message);
    msg[LINK_STATUS_AT_HOMED] = st.homed;
    put16(msg + LINK_STATUS_AT_SEQ, (uint16_t)(expected - 1u));
    if (!send(LINK_MSG_STATUS, msg, LINK_STATUS_SIZE)) {
        return 0;
    }
    told(cr);
    return 1;
}

/* CREDITS: the free slots counted after the last frame accepted, sent when the tick has
 * freed a slot since the host was last told, and again every LINK_CREDITS_REPEAT_TICKS
 * while slots stay free in RUN and the queued move has not reached its LAST piece (the
 * first report may be lost; the host has pieces to send). 12 bytes on the wire. */
static void report_credits(uint32_t tick)
{
    uint8_t c = credits();
    if (c < credits_told) {
        credits_told = c; /* the host's own frames took the slots: it knows */
    }
    if (!session_open || hello_pending || c == 0) {
        return;
    }
    if (c > credits_told ||
        (st.state == RT_STATE_RUN && have_prev &&
         (uint32_t)(tick - credits_told_at) >= LINK_CREDITS_REPEAT_TICKS)) {
        put16(msg + LINK_CREDITS_AT_SEQ, (uint16_t)(expected - 1u));
        msg[LINK_CREDITS_AT_CREDITS] = c;
        msg[LINK_CREDITS_AT_STATE] = st.state;
        if (send(LINK_MSG_CREDITS, msg, LINK_CREDITS_SIZE)) {
            told(c);
        }
    }
}

static uint8_t send_fault(void)
{
    msg[LINK_FAULT_AT_CODE] = st.fault;
    msg[LINK_FAULT_AT_JOINT] = st.fault_joint;
    msg[LINK_FAULT_AT_STATE] = st.state;
    put32(msg + LINK_FAULT_AT_TICK, st.tick);
    put32(msg + LINK_FAULT_AT_DETAIL, 0); /* detail: the runtime keeps none yet */
    return send(LINK_MSG_FAULT, msg, LINK_FAULT_SIZE);
}

static void send_heartbeat(void)
{
    put32(msg + LINK_BOARD_HEARTBEAT_AT_BOOT_ID, boot_id);
    put32(msg + LINK_BOARD_HEARTBEAT_AT_TICK, st.tick);
    msg[LINK_BOARD_HEARTBEAT_AT_STATE] = st.state;
    send(LINK_MSG_BOARD_HEARTBEAT, msg, LINK_BOARD_HEARTBEAT_SIZE);
}

/* ----------------------------------------------------------------------------- pieces */

static void discard_assembly(void)
{
    asm_next = 0;
    asm_slot = 0;
    if (checking) {
        rt_env_cancel();
        checking = 0;
        chk_dropped = 0;
        held_count = 0; /* they follow the frame whose check ends unanswered: resent */
    }
}

/* Bytes of Dk the runtime's piece pass keeps (RT_FD_BYTES_k; D0: all 8). */
static uint8_t fd_bytes(uint8_t k)
{
    return k == 1 ? RT_FD_BYTES_1 : k == 2 ? RT_FD_BYTES_2 : k == 3 ? RT_FD_BYTES_3
           : k == 4 ? RT_FD_BYTES_4 : RT_FD_BYTES_5;
}

/* Every D1..Dd of the frame's joints (little-endian int64 at b) fits its width: the bytes
 * from W_k up are the sign of byte W_k - 1. */
static uint8_t diffs_fit(const uint8_t *b, uint8_t count, uint8_t degree)
{
    uint8_t j, k, i;
    for (j = 0; j < count; j++) {
        b += 8; /* D0: any int64 */
        for (k = 1; k <= degree; k++, b += 8) {
            uint8_t w = fd_bytes(k);
            uint8_t sign = (uint8_t)((b[w - 1u] & 0x80u) ? 0xFFu : 0u);
            for (i = w; i < 8u; i++) {
                if (b[i] != sign) {
                    return 0;
                }
            }
        }
    }
    return 1;
}

/* A PIECE frame that is next in sequence: status, or PIECE_NO_SLOT. */
static uint8_t on_piece(const link_frame_t *f)
{
    const uint8_t *p = f->payload;
    uint32_t start;
    uint16_t ticks;
    uint8_t degree, first, count, flags, j;
    rt_slot_t *s;

    if (f->payload_len < LINK_PIECE_SIZE) {
        return LINK_ACK_BAD_MESSAGE;
    }
    start = get32(p + LINK_PIECE_AT_START_TICK);
    ticks = get16(p + LINK_PIECE_AT_TICKS);
    degree = p[LINK_PIECE_AT_DEGREE];
    first = p[LINK_PIECE_AT_JOINT_FIRST];
    count = p[LINK_PIECE_AT_COUNT];
    flags = p[LINK_PIECE_AT_FLAGS];
    if (flags & (uint8_t)~RT_PIECE_LAST) {
        return LINK_ACK_BAD_MESSAGE;
    }
    if (degree > PIECES_MAX_DEGREE) {
        return LINK_ACK_BAD_PIECE;
    }
    if (f->payload_len != LINK_PIECE_SIZE + LINK_PIECE_ITEM_SIZE * count * (degree + 1u)) {
        return LINK_ACK_BAD_MESSAGE;
    }
    if (ticks == 0 || count == 0 || (uint16_t)first + count > ARMLOOP_N_JOINTS ||
        !diffs_fit(p + LINK_PIECE_SIZE, count, degree)) {
        return LINK_ACK_BAD_PIECE;
    }
    if (asm_next == 0) {
        if (first != 0) {
            discard_assembly();
            return LINK_ACK_DISCONTINUOUS;
        }
        if (have_prev && rt_queue_used() != 0 && start != prev_end) {
            return LINK_ACK_DISCONTINUOUS;
        }
        s = rt_queue_back();
        if (s == 0) {
            return PIECE_NO_SLOT;
        }
        s->start_tick = start;
        s->ticks = ticks;
        s->flags = flags;
        asm_slot = s;
        asm_degree = degree;
        asm_continues = (uint8_t)(have_prev && rt_queue_used() != 0);
    } else {
        s = asm_slot;
        if (first != asm_next || start != s->start_tick || ticks != s->ticks ||
            flags != s->flags || degree != asm_degree) {
            discard_assembly();
            return LINK_ACK_DISCONTINUOUS;
        }
    }
    for (j = 0; j < count; j++) {
        int64_t d[PIECES_MAX_DEGREE + 1];
        uint8_t i;
        for (i = 0; i <= degree; i++) {
            const uint8_t *b =
                p + LINK_PIECE_SIZE + LINK_PIECE_ITEM_SIZE * ((uint16_t)j * (degree + 1u) + i);
            d[i] = (int64_t)((uint64_t)get32(b) | (uint64_t)get32(b + 4) << 32);
        }
        pieces_fd_load(&s->joint[first + j], d, degree);
    }
    /* the envelope check of these joints, in the polls that follow (piece_checked) */
    rt_env_begin(s, first, count, asm_continues);
    chk_first = first;
    chk_count = count;
    return PIECE_CHECKING;
}

/* The envelope check of the frame's joints ended with status: commit the slot once its
 * last joint passed, or drop the assembly. A slot checked as the continuation of a
 * committed piece is committed only while that piece is still queued: an underrun, a
 * lost link or a fault may have flushed it (and the board stopped) while the slot was
 * assembled or checked, and the slot would then begin a new move at the old one's
 * speed, not at rest (DISCONTINUOUS, the slot dropped). */
static uint8_t piece_checked(uint8_t status)
{
    rt_slot_t *s = asm_slot;
    uint8_t orphan = 0;
    if (status != LINK_ACK_OK || s == 0) {
        discard_assembly();
        return status;
    }
    asm_next = (uint8_t)(chk_first + chk_count);
    if (asm_next == ARMLOOP_N_JOINTS) {
        LINK_ATOMIC
        {
            /* the tick pops and flushes the queue: test and commit without one between */
            if (asm_continues && rt_queue_used() == 0) {
                orphan = 1;
            } else {
                rt_queue_commit();
            }
        }
        if (orphan) {
            discard_assembly();
            return LINK_ACK_DISCONTINUOUS;
        }
        rt_env_accept();
        have_prev = (s->flags & RT_PIECE_LAST) == 0;
        prev_end = s->start_tick + s->ticks;
        discard_assembly();
    }
    return LINK_ACK_OK;
}

/* ----------------------------------------------------------------------------- PIL */

#if LINK_PIL_SUPPORTED
static uint16_t pil_run(const armloop_inputs_t *in, armloop_outputs_t *out)
{
#if defined(__AVR__)
    /* TCNT1 before and after, interrupts enabled throughout: the figure includes any
     * interrupt served meanwhile (a control tick among them once per period). */
    uint16_t t0, t1;
    uint32_t c;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t0 = timer_count(); }
    armloop_control_step(&pil_state, in, out);
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t1 = timer_count(); }
    c = timer_cycles(t0, t1, t1 < t0); /* a step is shorter than one period */
    return (uint16_t)(c > 0xFFFFu ? 0xFFFFu : c);
#else
    armloop_control_step(&pil_state, in, out);
    return 0; /* no cycle count on the host */
#endif
}

static uint8_t on_pil(const link_frame_t *f)
{
    armloop_inputs_t in;
    armloop_outputs_t out;
    const uint8_t *p = f->payload;
    uint8_t j, n = ARMLOOP_N_JOINTS;
    uint32_t word;
    uint16_t cycles;

    if (f->payload_len < LINK_PIL_STEP_SIZE || f->payload[LINK_PIL_STEP_AT_COUNT] != LINK_PIL_INPUTS ||
        f->payload_len != LINK_PIL_STEP_SIZE + LINK_PIL_STEP_ITEM_SIZE * LINK_PIL_INPUTS) {
        return LINK_ACK_BAD_MESSAGE;
    }
    if (state_now() != RT_STATE_LIMP) {
        return LINK_ACK_BAD_STATE;
    }
    p += LINK_PIL_STEP_SIZE;
    for (j = 0; j < n; j++) {
        in.q_meas[j] = (int32_t)get32(p + LINK_PIL_STEP_ITEM_SIZE * j);
        in.q_des[j] = (int32_t)get32(p + LINK_PIL_STEP_ITEM_SIZE * (n + j));
        in.qd_des[j] = (int32_t)get32(p + LINK_PIL_STEP_ITEM_SIZE * (2u * n + j));
        in.qdd_des[j] = (int32_t)get32(p + LINK_PIL_STEP_ITEM_SIZE * (3u * n + j));
    }
    word = get32(p + LINK_PIL_STEP_ITEM_SIZE * 4u * n);
    in.mode = (uint8_t)word;
    in.ff = (uint8_t)(word >> 8);
    if (word & LINK_PIL_RESET) {
        armloop_control_reset(&pil_state, in.q_meas);
    }
    cycles = pil_run(&in, &out);
    put16(pil_result + LINK_PIL_RESULT_AT_SEQ, f->seq);
    put16(pil_result + LINK_PIL_RESULT_AT_CYCLES, cycles);
    pil_result[LINK_PIL_RESULT_AT_COUNT] = LINK_PIL_OUTPUTS;
    {
        uint8_t *o = pil_result + LINK_PIL_RESULT_SIZE;
        for (j = 0; j < n; j++) {
            put32(o + LINK_PIL_RESULT_ITEM_SIZE * j, (uint32_t)(int32_t)out.duty[j]);
            put32(o + LINK_PIL_RESULT_ITEM_SIZE * (n + j), (uint32_t)out.torque[j]);
            put32(o + LINK_PIL_RESULT_ITEM_SIZE * (2u * n + j), (uint32_t)out.ff[j]);
        }
    }
    pil_seq = f->seq;
    send(LINK_MSG_PIL_RESULT, pil_result, sizeof pil_result);
    return LINK_ACK_OK;
}
#endif

/* ----------------------------------------------------------------------------- dispatch */

static uint8_t is_sequenced(uint8_t type)
{
    return type >= LINK_SEQ_FIRST && type <= LINK_SEQ_LAST;
}

static uint8_t run_sequenced(const link_frame_t *f)
{
    uint8_t len = f->payload_len;
    const uint8_t *p = f->payload;
    switch (f->type) {
    case LINK_MSG_PIECE:
        return on_piece(f);
    case LINK_MSG_START:
        return len == LINK_START_SIZE ? rt_cmd_start() : LINK_ACK_BAD_MESSAGE;
    case LINK_MSG_STOP:
        if (len != LINK_STOP_SIZE) {
            return LINK_ACK_BAD_MESSAGE;
        }
        discard_assembly();
        return rt_cmd_stop();
    case LINK_MSG_LIMP:
        return len == LINK_LIMP_SIZE ? rt_cmd_limp(get32(p + LINK_LIMP_AT_CONFIRM))
                                     : LINK_ACK_BAD_MESSAGE;
    case LINK_MSG_CLEAR_FAULT:
        return len == LINK_CLEAR_FAULT_SIZE ? rt_cmd_clear_fault(p[LINK_CLEAR_FAULT_AT_CODE])
                                            : LINK_ACK_BAD_MESSAGE;
    case LINK_MSG_HOME:
        return len == LINK_HOME_SIZE ? rt_cmd_home(p[LINK_HOME_AT_JOINTS], p[LINK_HOME_AT_ACTION])
                                     : LINK_ACK_BAD_MESSAGE;
    case LINK_MSG_TELEMETRY_RATE:
        if (len != LINK_TELEMETRY_RATE_SIZE) {
            return LINK_ACK_BAD_MESSAGE;
        }
        joints_period = get16(p + LINK_TELEMETRY_RATE_AT_JOINTS_PERIOD);
        status_period = get16(p + LINK_TELEMETRY_RATE_AT_STATUS_PERIOD);
        return LINK_ACK_OK;
    case LINK_MSG_PIL_STEP:
#if LINK_PIL_SUPPORTED
        return on_pil(f);
#else
        return LINK_ACK_BAD_MESSAGE;
#endif
    default:
        return LINK_ACK_BAD_MESSAGE;
    }
}

/* Frame seq (the expected one) done with status: the next is expected; ACK it. */
static void answer(uint16_t seq, uint8_t status)
{
    expected++;
    gap_naked = 0;
    last_status = status;
    send_ack(seq, status);
}

/* A piece check in progress: run it until it ends, a byte waits in the receive ring or
 * the control tick advances (the reports of the new tick are due); answer its frame when
 * it ends. rt_env_run checks RT_ENV_STATES_PER_RUN states a call (one on the AVR: a state
 * near a limit costs thousands of cycles), so the receiver is served within one state
 * whatever the states cost: no byte waits longer than a state, and the ring never fills
 * during a check. */
static void check_poll(void)
{
    uint8_t status;
    uint32_t tick;
    if (!checking || uart_tx_free() < SHORT_ANSWER_ROOM) {
        return;
    }
    tick = tick_now();
    do {
        status = rt_env_run();
    } while (status == RT_ENV_BUSY && uart_rx_waiting() == 0 && tick_now() == tick);
    if (status == RT_ENV_BUSY) {
        if (!chk_told) {
            /* the check outlasts this poll: the host learns the frame arrived, so its
             * retransmission timer does not run out while the board checks */
            chk_told = 1;
            send_ack(expected, LINK_ACK_CHECKING);
        }
        return;
    }
    checking = 0;
    answer(expected, piece_checked(status)); /* expected stays put during the check */
    if (chk_dropped) {
        chk_dropped = 0;
        gap_naked = 1;
        n_gaps++;
        send_nak(expected, LINK_NAK_GAP);
    }
}

/* Keep frame f (d = its distance from expected) while a check runs: 1 if it was kept
 * (or is a copy of one kept), 0 if there is no room for it. */
static uint8_t hold_frame(const link_frame_t *f, uint16_t d)
{
    if (d <= held_count) {
        return 1; /* the host sent a held frame again */
    }
#if LINK_HOLD_FRAMES > 0
    if (d == held_count + 1u && held_count < LINK_HOLD_FRAMES) {
        uint8_t i = (uint8_t)(held_first + held_count);
        held_frame_t *h = &held[i >= LINK_HOLD_FRAMES ? i - LINK_HOLD_FRAMES : i];
        h->type = f->type;
        h->flags = f->flags;
        h->seq = f->seq;
        h->len = f->payload_len;
        memcpy(h->payload, f->payload, f->payload_len);
        held_count++;
        return 1;
    }
#else
    (void)f;
#endif
    return 0;
}

static void on_sequenced(const link_frame_t *f, uint8_t flags_ok);

/* Transmit-ring room the answers to frame f need. */
static uint8_t answer_room(const link_frame_t *f)
{
    return f->type == LINK_MSG_PIL_STEP ? ANSWER_ROOM : SHORT_ANSWER_ROOM;
}

/* The held frames in order, once no check runs and the answers have room. */
static void hold_poll(void)
{
#if LINK_HOLD_FRAMES > 0
    while (held_count && !checking) {
        const held_frame_t *h = &held[held_first];
        link_frame_t f;
        f.type = h->type;
        f.flags = h->flags;
        f.seq = h->seq;
        f.payload = h->payload;
        f.payload_len = h->len;
        if (uart_tx_free() < answer_room(&f)) {
            return;
        }
        held_first = (uint8_t)(held_first + 1u == LINK_HOLD_FRAMES ? 0u : held_first + 1u);
        held_count--;
        on_sequenced(&f, (f.flags & (uint8_t)~LINK_FLAG_RETX) == 0);
        check_poll(); /* a held piece now checked: its ACK(CHECKING) before any report */
    }
#endif
}

static void on_sequenced(const link_frame_t *f, uint8_t flags_ok)
{
    uint16_t d;
    if (!session_open) {
        send_nak(0, LINK_NAK_NO_SESSION);
        return;
    }
    d = (uint16_t)(f->seq - expected);
    if (d == 0) {
        uint8_t status;
        if (checking) {
            /* the frame being checked, sent again (the ACK(CHECKING) was lost): its ACK
             * follows the check */
            send_ack(expected, LINK_ACK_CHECKING);
            return;
        }
        if (!flags_ok) {
            n_bad_message++;
            status = LINK_ACK_BAD_MESSAGE;
        } else {
            status = run_sequenced(f);
            if (status == PIECE_NO_SLOT) {
                send_nak(expected, LINK_NAK_QUEUE_FULL);
                return; /* not consumed: the same sequence number is expected again */
            }
            if (status == PIECE_CHECKING) {
                checking = 1; /* consumed; answered when the check ends (check_poll) */
                chk_told = 0;
                return;
            }
            if (status == LINK_ACK_BAD_MESSAGE) {
                n_bad_message++;
            }
        }
        answer(f->seq, status);
    } else if (d < 0x8000u) {
        if ((checking || held_count) && hold_frame(f, d)) {
            /* a later frame while the one before is checked: held */
        } else if (checking) {
            /* no room in the hold: dropped; one NAK(GAP) when the check ends sends the
             * host back to it at once */
            chk_dropped = 1;
        } else if (!gap_naked) {
            gap_naked = 1;
            n_gaps++;
            send_nak(expected, LINK_NAK_GAP);
        }
    } else {
        n_dups++;
#if LINK_PIL_SUPPORTED
        if (f->type == LINK_MSG_PIL_STEP && pil_seq == f->seq) {
            send(LINK_MSG_PIL_RESULT, pil_result, sizeof pil_result);
        }
#endif
        send_ack((uint16_t)(expected - 1u), last_status);
    }
}

static void on_hello(const link_frame_t *f)
{
    session_open = 1;
    session_id = get16(f->payload + LINK_HELLO_AT_SESSION);
    held_count = 0;
    expected = 1;
    last_status = LINK_ACK_OK;
    gap_naked = 0;
    link_lost = 0;
    have_prev = 0;
    discard_assembly();
#if LINK_PIL_SUPPORTED
    pil_seq = SEQ_NONE;
#endif
    rt_get_status(&st);
    if (st.state == RT_STATE_RUN || st.state == RT_STATE_STOPPING || st.queue_used != 0) {
        /* the old host is gone: stop and flush before the new one may queue pieces */
        rt_cmd_stop();
        hello_pending = 1;
        hello_tick = st.tick;
    } else if (!send_banner()) {
        hello_pending = 1; /* no room yet: the next poll sends it */
        hello_tick = st.tick - 1u;
    }
}

static void on_frame(const link_frame_t *f)
{
    uint8_t flags_ok = (f->flags & (uint8_t)~LINK_FLAG_RETX) == 0;
    last_rx = link_platform_clock();
    if (is_sequenced(f->type)) {
        on_sequenced(f, flags_ok);
        return;
    }
    if (!flags_ok) {
        n_bad_message++;
        return;
    }
    switch (f->type) {
    case LINK_MSG_HELLO:
        if (f->payload_len == LINK_HELLO_SIZE) {
            on_hello(f);
            return;
        }
        break;
    case LINK_MSG_HEARTBEAT:
        if (f->payload_len == LINK_HEARTBEAT_SIZE) {
            return; /* a sign of life, nothing more */
        }
        break;
    case LINK_MSG_ESTOP:
        if (f->payload_len == LINK_ESTOP_SIZE) {
            rt_cmd_estop();
            discard_assembly();
            return;
        }
        break;
    default:
        break;
    }
    n_bad_message++;
}

/* ----------------------------------------------------------------------------- the hooks */

static void reports(void)
{
    uint32_t tick;
    rt_get_status(&st);
    tick = st.tick;
    if (st.fault != reported_fault) {
        if (st.fault == RT_FAULT_NONE) {
            reported_fault = RT_FAULT_NONE;
        } else if (send_fault()) {
            reported_fault = st.fault;
            if (st.fault == RT_FAULT_UNDERRUN) {
                n_underruns++;
            }
        }
    }
    report_credits(tick);
    if (joints_period != 0 && (uint32_t)(tick - joints_at) >= joints_period && send_joints()) {
        joints_at = tick;
    }
    if (status_period != 0 && (uint32_t)(tick - status_at) >= status_period && send_status()) {
        status_at = tick;
    }
}

void rt_link_init(void)
{
    uart_init();
    link_decoder_init(&dec);
    boot_id = link_platform_boot_id();
    session_id = 0;
    last_rx = last_tx = link_platform_clock();
    send_banner(); /* the boot banner, session 0 */
}

void rt_link_poll(void)
{
    uint8_t b;
    uint32_t now;
    check_poll();
    hold_poll();
    for (;;) {
        link_frame_t f;
        if (!rx_pending) {
            if (hello_pending || uart_tx_free() < SHORT_ANSWER_ROOM || !uart_getc(&b)) {
                break;
            }
            if (link_decoder_feed(&dec, b) != LINK_OK) {
                continue;
            }
        }
        /* a frame: answered once the transmit ring has room for its answers, the bytes
         * after it staying in the receive ring meanwhile */
        link_decoder_frame(&dec, &f);
        rx_pending = uart_tx_free() < answer_room(&f);
        if (rx_pending) {
            break;
        }
        on_frame(&f);
        check_poll(); /* a piece just loaded: its first part now, before more bytes */
        hold_poll();
    }
    if (hello_pending) {
        rt_get_status(&st);
        if (st.tick != hello_tick && send_banner()) {
            hello_pending = 0;
        }
    }
    {
        uint32_t tick = tick_now();
        if (tick != seen_tick) {
            seen_tick = tick;
            reports();
        }
    }
    now = link_platform_clock();
    if (session_open && !link_lost && (uint32_t)(now - last_rx) >= LINK_TIMEOUT_TICKS) {
        link_lost = 1;
        rt_cmd_link_lost();
    }
    if ((uint32_t)(now - last_tx) >= LINK_HEARTBEAT_TICKS) {
        rt_get_status(&st);
        send_heartbeat();
    }
}

/* ----------------------------------------------------------------------------- AVR hooks */

#if defined(__AVR__)
#define LINK_EEPROM_BOOT_COUNTER ((uint32_t *)0)

uint32_t link_platform_clock(void)
{
    uint32_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = rt_tick_count; }
    return t;
}

/* A counter in EEPROM bytes 0-3, +1 at every boot (an erased EEPROM reads 0xFFFFFFFF:
 * the first boot is 0). eeprom_update_dword writes only the bytes that change. */
uint32_t link_platform_boot_id(void)
{
    uint32_t id = eeprom_read_dword(LINK_EEPROM_BOOT_COUNTER) + 1u;
    eeprom_update_dword(LINK_EEPROM_BOOT_COUNTER, id);
    return id;
}
#endif
