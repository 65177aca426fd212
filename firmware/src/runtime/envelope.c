/* The motion envelope check of loaded pieces: see envelope.h and docs/safety.md. */
#include "envelope.h"

#include <string.h>

#include "armloop_protocol.h"
#include "armloop_runtime.h"
#include "board_rom.h"
#include "fd_bits.h"

static const rt_env_joint_t env_joints[ARMLOOP_N_JOINTS] BOARD_ROM = RT_ENV_JOINTS;
/* D1's and D2's top four bytes of their widths: byte moves (armloop.codegen.envelope) */
#define SPEED_SHIFT (RT_FD_BYTES_1 > 4 ? 8 * (RT_FD_BYTES_1 - 4) : 0)
#define ACCEL_SHIFT (RT_FD_BYTES_2 > 4 ? 8 * (RT_FD_BYTES_2 - 4) : 0)
_Static_assert(SPEED_SHIFT % 8 == 0 && SPEED_SHIFT <= 32 && ACCEL_SHIFT <= 32, "byte moves");

static const uint8_t fd_width[PIECES_MAX_DEGREE] = {
    RT_FD_BYTES_1, RT_FD_BYTES_2, RT_FD_BYTES_3, RT_FD_BYTES_4, RT_FD_BYTES_5};

/* the committed pieces' ends, and the ends of the joints being checked */
static int32_t end_q8[ARMLOOP_N_JOINTS], end_v[ARMLOOP_N_JOINTS];
static int32_t new_q8[ARMLOOP_N_JOINTS], new_v[ARMLOOP_N_JOINTS];

static struct {
    const rt_slot_t *slot;
    pieces_fd_t p;      /* the joint's piece, stepped */
    uint16_t k;         /* next state to check */
    uint8_t j, last_j;  /* joint being checked, the last one to check */
    uint8_t continues;
    uint8_t last;       /* a LAST piece: state n is never output, not checked */
    uint8_t active;
    uint8_t started;    /* p and c hold joint j */
    uint8_t refused_j;
    uint16_t refused_k;
} chk;

/* Dk fits its w bytes: the bytes from w up are the sign of byte w - 1. */
static inline uint8_t fits(const uint64_t *d, uint8_t w)
{
    const uint8_t *b = (const uint8_t *)d; /* little-endian, as the AVR and x86 */
    uint8_t sign = (uint8_t)((b[w - 1u] & 0x80u) ? 0xFFu : 0u), i;
    for (i = w; i < 8u; i++) {
        if (b[i] != sign) {
            return 0;
        }
    }
    return 1;
}

/* (int32_t)(D >> 8 * byte) for byte <= 4: a 4-byte load (little-endian, as the AVR and
 * x86), what the generic reader costs a call and a shift loop for. */
static inline int32_t top4(const uint64_t *d, uint8_t byte)
{
    int32_t v;
    memcpy(&v, (const uint8_t *)d + byte, sizeof v);
    return v;
}

static int32_t abs_diff(int32_t a, int32_t b)
{
    int32_t d = a - b; /* both well inside int32: positions Q8, v' < 2^15 */
    return d < 0 ? -d : d;
}

/* The checks of one state of joint chk.j (k = chk.k, n = the slot's ticks). D1 and D2
 * are compared by the top four bytes of their widths (which hold the bounds, fd_widths: a
 * D1 or D2 past its width is past its bound); v' = D1 >> v_shift, a shift of the joint's
 * own, is read only where it is needed. */
static uint8_t check_state(const rt_env_joint_t *c, uint16_t k, uint16_t n)
{
    const pieces_fd_t *p = &chk.p;
    uint8_t i, deg = p->degree;
    int32_t q8, v = 0, room = 0;
    uint8_t near = 0, moving = 0, up = 0;
    if (k < n) { /* state n keeps only D0 and D1 (the next piece, a stop) */
        for (i = 3; i <= deg; i++) {
            if (!fits(&p->d[i], fd_width[i - 1u])) {
                return LINK_ACK_BAD_PIECE;
            }
        }
    }
    q8 = top4(&p->d[0], 4);
    if (q8 < c->lo8 || q8 > c->hi8) {
        return LINK_ACK_LIMIT;
    }
    if (deg >= 1) {
        int32_t vs = top4(&p->d[1], SPEED_SHIFT / 8);
        if (vs < -c->v_lim || vs >= c->v_lim) {
            return LINK_ACK_SPEED;
        }
        moving = !rt_fd_zero(&p->d[1]);
        up = !rt_fd_negative(&p->d[1]);
    }
    if (deg >= 2 && k < n) { /* D2 of state n feeds no output */
        int32_t a = top4(&p->d[2], ACCEL_SHIFT / 8);
        if (a < -c->a_lim || a >= c->a_lim) {
            return LINK_ACK_ACCEL;
        }
    }
    if (moving) {
        room = (up ? c->hi8 - q8 : q8 - c->lo8) + c->slack8;
        near = room < c->brake_zone;
    }
    if (near || k == 0 || k == n) {
        v = RT_FD_BITS(&p->d[1], c->v_shift);
    }
    if (near) {
        /* a stop from here ends within the limit plus the slack */
        int32_t u = v >= 0 ? v + 1 + c->half_decel : -v + c->half_decel;
        if (((uint64_t)((uint32_t)((uint16_t)u) * (uint16_t)u) << c->brake_shift) >
            (uint64_t)(uint32_t)room * c->brake_mul) {
            return LINK_ACK_LIMIT;
        }
    }
    if (k == 0) {
        if (chk.continues) {
            if (abs_diff(q8, end_q8[chk.j]) > c->cont_q8 ||
                abs_diff(v, end_v[chk.j]) > c->cont_v) {
                return LINK_ACK_DISCONTINUOUS;
            }
        } else if (v < -c->cont_v || v > c->cont_v) {
            return LINK_ACK_DISCONTINUOUS;
        }
    }
    if (k == n) {
        new_q8[chk.j] = q8;
        new_v[chk.j] = v;
    }
    return LINK_ACK_OK;
}

void rt_env_begin(const rt_slot_t *s, uint8_t first, uint8_t count, uint8_t continues)
{
    chk.last = (uint8_t)((s->flags & RT_PIECE_LAST) != 0);
    chk.slot = s;
    chk.j = first;
    chk.last_j = (uint8_t)(first + count - 1u);
    chk.continues = continues;
    chk.started = 0;
    chk.active = 1;
}

uint8_t rt_env_run(void)
{
    uint16_t budget = RT_ENV_STATES_PER_RUN;
    const uint16_t n = chk.slot->ticks;
    rt_env_joint_t c; /* the joint's constants, on the stack: static RAM is the queue's */
    if (!chk.active) {
        return LINK_ACK_OK;
    }
    board_rom_copy(&c, &env_joints[chk.j], sizeof c);
    while (budget--) {
        uint8_t status;
        if (!chk.started) {
            memcpy(&chk.p, &chk.slot->joint[chk.j], sizeof chk.p);
            board_rom_copy(&c, &env_joints[chk.j], sizeof c);
            chk.k = 0;
            chk.started = 1;
        }
        status = chk.last && chk.k == n ? LINK_ACK_OK : check_state(&c, chk.k, n);
        if (status != LINK_ACK_OK) {
            chk.refused_j = chk.j;
            chk.refused_k = chk.k;
            chk.active = 0;
            return status;
        }
        if (chk.k == n) {
            if (chk.j == chk.last_j) {
                chk.active = 0;
                return LINK_ACK_OK;
            }
            chk.j++;
            chk.started = 0;
            continue;
        }
        if (chk.k == 0 && chk.p.degree <= 1) {
            /* constant velocity: every check is monotone in k (position, the room to the
             * limit ahead), so the states between the first and the last say nothing new */
            uint16_t to = chk.last ? (uint16_t)(n - 1u) : n;
            if (to > 1u) {
                chk.p.d[0] += chk.p.d[1] * to; /* wrapping, as `to` single steps */
                chk.k = to;
                continue;
            }
        }
        pieces_fd_step(&chk.p);
        chk.k++;
    }
    return RT_ENV_BUSY;
}

void rt_env_accept(void)
{
    memcpy(end_q8, new_q8, sizeof end_q8);
    memcpy(end_v, new_v, sizeof end_v);
}

void rt_env_cancel(void)
{
    chk.active = 0;
}

uint8_t rt_env_refused_joint(void)
{
    return chk.refused_j;
}

uint16_t rt_env_refused_tick(void)
{
    return chk.refused_k;
}
