/* Homing: see homing.h and codegen/homing.py. */
#include "homing.h"

#include "fixed.h"
#include "hal.h"
#include "runtime.h"
#include "safety.h"

static const rt_home_joint_t home_c[ARMLOOP_N_JOINTS] BOARD_ROM = RT_HOMING_JOINTS;
#define HOME_I32(j, field) ((int32_t)board_rom_read_u32(&home_c[j].field))
#define HOME_U16(j, field) ((uint16_t)board_rom_read_u16(&home_c[j].field))
#define HOME_U8(j, field) (board_rom_read_u8(&home_c[j].field))

uint8_t rt_homed;
uint8_t rt_home_joint;
static uint8_t pending;  /* joints still to search, rt_home_joint among them */
static uint8_t leaving;  /* the search began on the switch: moving off it first */
static uint32_t left;    /* ticks of travel left */
static uint16_t stall;   /* ticks within one count of anchor */
static int32_t anchor;

static uint8_t searches(uint8_t method)
{
    return method == RT_HOME_SWITCH || method == RT_HOME_INDEX || method == RT_HOME_HARD_STOP;
}

/* Joint j's count becomes `want` now (the hardware counter, this tick's q_meas and what
 * follows it in the runtime move with it: the arm does not move). */
static void set_count(uint8_t j, int32_t want, int32_t *q_meas)
{
    int32_t d = fx_sub_wrap32(want, q_meas[j]);
    board_irq_t s = board_irq_save();
    board_irq_off();
    RT_SHIFT_COUNT(j, d);
    board_irq_restore(s);
    q_meas[j] = want;
    safety_shift_joint(j, d);
}

void homing_boot(int32_t *q_meas)
{
    uint8_t j;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
        if (!(RT_ABSOLUTE_JOINTS & (1u << j))) { /* the power-up pose is the boot count */
            set_count(j, fx_add_wrap32(q_meas[j], HOME_I32(j, boot_counts)), q_meas);
        }
    }
    rt_homed = RT_BOOT_HOMED;
    pending = 0;
}

static uint8_t input(uint8_t j)
{
    uint8_t v;
    RT_HOME_INPUT(j, v);
    return v;
}

static void start_joint(void)
{
    uint8_t j = 0;
    while (!(pending & (1u << j))) {
        j++;
    }
    rt_home_joint = j;
    leaving = HOME_U8(j, method) != RT_HOME_HARD_STOP && input(j);
    left = board_rom_read_u32(&home_c[j].travel_ticks);
    stall = 0;
}

void homing_take(uint8_t joints, uint8_t action, int32_t *q_meas)
{
    uint8_t j;
    if (action != 0u) { /* at rest now: the rest joints' counts become their rest angle */
        for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
            if ((joints & (1u << j)) && HOME_U8(j, method) == RT_HOME_REST) {
                set_count(j, HOME_I32(j, position), q_meas);
                rt_homed = (uint8_t)(rt_homed | (1u << j));
            }
        }
        return;
    }
    pending = 0;
    for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
        if ((joints & (1u << j)) && searches(HOME_U8(j, method))) {
            pending = (uint8_t)(pending | (1u << j));
        }
    }
    if (pending) {
        start_joint();
        rt_s.state = RT_STATE_HOMING;
    }
}

/* The searched joint holds where it is measured (its setpoint led it). */
static void hold_searched(const int32_t *q_meas)
{
    uint8_t j = rt_home_joint;
    rt_s.hold_q8[j] = fx_shl_wrap32(q_meas[j], 8);
    rt_in.q_des[j] = rt_s.hold_q8[j];
}

static __attribute__((noinline)) void found(int32_t *q_meas)
{
    uint8_t j = rt_home_joint;
    set_count(j, HOME_I32(j, position), q_meas);
    hold_searched(q_meas);
    RT_CLAMP_SETPOINTS(rt_s.hold_q8);
    rt_s.ctl.integral[j] = 0; /* what pushed the search: gravity has its feedforward */
    rt_homed = (uint8_t)(rt_homed | (1u << j));
    pending = (uint8_t)(pending & ~(1u << j));
    if (pending) {
        start_joint();
    } else {
        rt_s.state = RT_STATE_HOLD;
    }
}

static __attribute__((noinline)) void failed(const int32_t *q_meas)
{
    uint8_t j = rt_home_joint;
    hold_searched(q_meas);
    pending = 0;
    rt_s.state = RT_STATE_HOLD;
    safety_fault(RT_FAULT_HOMING, j);
}

uint8_t homing_can(uint8_t j, uint8_t action)
{
    uint8_t m = HOME_U8(j, method);
    return action == 0u ? searches(m) : m == RT_HOME_REST;
}

int32_t homing_inside(uint8_t j)
{
    return HOME_I32(j, boot_counts);
}

void homing_abort(void)
{
    if (rt_s.state == RT_STATE_HOMING) {
        hold_searched(rt_in.q_meas);
        pending = 0;
        rt_s.state = RT_STATE_HOLD;
    }
}

void homing_step(int32_t *q_meas)
{
    uint8_t j = rt_home_joint, m = HOME_U8(j, method);
    int32_t step, h, meas8, lead;
    if (left == 0u) {
        failed(q_meas);
        return;
    }
    left--;
    if (m != RT_HOME_HARD_STOP) {
        uint8_t on = input(j);
        if (leaving) {
            leaving = on;
        } else if (on) {
            found(q_meas);
            return;
        }
    }
    step = HOME_I32(j, step_q8);
    if (leaving) {
        step = -step;
    }
    h = fx_add_wrap32(rt_s.hold_q8[j], step);
    meas8 = fx_shl_wrap32(q_meas[j], 8);
    lead = HOME_I32(j, lead_q8);
    if (fx_sub_wrap32(h, meas8) > lead) {
        h = fx_add_wrap32(meas8, lead);
    } else if (fx_sub_wrap32(h, meas8) < -lead) {
        h = fx_sub_wrap32(meas8, lead);
    }
    rt_s.hold_q8[j] = h;
}

void homing_limit(int32_t *torque, int16_t *duty)
{
    uint8_t j = rt_home_joint;
    int32_t t = HOME_I32(j, torque);
    int16_t d = (int16_t)board_rom_read_u16(&home_c[j].duty);
    if (torque[j] > t) {
        torque[j] = t;
    } else if (torque[j] < -t) {
        torque[j] = -t;
    }
    if (duty[j] > d) {
        duty[j] = d;
    } else if (duty[j] < -d) {
        duty[j] = (int16_t)-d;
    }
}

void homing_watch(int32_t *q_meas)
{
    uint8_t j = rt_home_joint;
    int32_t moved = fx_sub_wrap32(q_meas[j], anchor);
    if (stall == 0u || moved > 1 || moved < -1) {
        anchor = q_meas[j];
        stall = 1;
    } else if (++stall >= HOME_U16(j, stall_ticks)) {
        stall = 0;
        if (HOME_U8(j, method) == RT_HOME_HARD_STOP) {
            found(q_meas);
        } else {
            failed(q_meas); /* blocked before the switch */
        }
    }
}
