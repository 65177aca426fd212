/* Homing: the pose of the quadrature joints after a boot (codegen/homing.py, the
 * constants and the rules; docs/safety.md "Homing"). At boot every quadrature count is
 * set to its joint's boot count and RT_BOOT_HOMED joints are homed; the others are held
 * where they are and START is refused until HOME has found them. Only the control ISR
 * runs these but rt_cmd_home (runtime.h). */
#ifndef ARMLOOP_RUNTIME_HOMING_H
#define ARMLOOP_RUNTIME_HOMING_H

#include <stdint.h>

#include "armloop_model.h"

/* One joint's constants (armloop_runtime.h RT_HOMING_JOINTS). */
typedef struct {
    int32_t position;     /* counts at the reference */
    int32_t boot_counts;  /* the count set at boot */
    int32_t step_q8;      /* setpoint motion per tick, counts Q8, signed */
    int32_t lead_q8;      /* the setpoint's largest distance from the measured position */
    int32_t torque;       /* torque clamp during the search (the control step's units) */
    uint32_t travel_ticks; /* ticks of search before fault HOMING */
    int16_t duty;         /* the duty of that torque */
    uint16_t stall_ticks; /* ticks within one count that make a stall */
    uint8_t method;       /* codegen/homing.py METHODS */
} rt_home_joint_t;

#define RT_HOME_NONE 0u
#define RT_HOME_REST 1u
#define RT_HOME_SWITCH 2u
#define RT_HOME_INDEX 3u
#define RT_HOME_HARD_STOP 4u

/* bit j: joint j's pose is known */
extern uint8_t rt_homed;
/* the joint being searched in HOMING */
extern uint8_t rt_home_joint;

/* Boot: every quadrature count moved by its boot count (the power-up pose is the boot
 * count; q_meas follows), RT_BOOT_HOMED homed. */
void homing_boot(int32_t *q_meas);
/* The HOME request taken in HOLD: action 0 searches the joints of `joints` that have a
 * search method (state HOMING), 1 states the rest joints of `joints` are at rest now.
 * q_meas (this tick's) follows any count set. */
void homing_take(uint8_t joints, uint8_t action, int32_t *q_meas);
/* HOMING: this tick's hold poses (the searched joint's moving, the others' held); a
 * switch found sets the count (q_meas follows). */
void homing_step(int32_t *q_meas);
/* HOMING, after the control step: the searched joint's torque and duty clamped. */
void homing_limit(int32_t *torque, int16_t *duty);
/* HOMING, after the write: the stall watch of the searched joint (torque: this tick's). */
void homing_watch(int32_t *q_meas);
/* Joint j can take HOME's action (0: it has a search method; 1: it is a rest joint). */
uint8_t homing_can(uint8_t j, uint8_t action);
/* A count of joint j inside its limits (its boot count). */
int32_t homing_inside(uint8_t j);
/* Leave HOMING (STOP, a fault elsewhere): the joint stays unhomed. */
void homing_abort(void);

#endif
