/* The board's side of the link protocol (docs/protocol.md), run from the main loop.
 *
 * rt_link_init / rt_link_poll (runtime.h) are defined here: frames are parsed and
 * dispatched in the main loop, never in the control ISR, and nothing here waits:
 * a poll takes the bytes the UART has received, answers each good frame, sends the
 * reports that are due and returns. When the transmit ring has no room for the
 * answer of one more frame, received bytes stay in the receive ring until it has.
 *
 * Clocks: telemetry periods count control ticks (rt_get_status().tick); heartbeats
 * and the host-silence timeout use link_platform_clock(), in control ticks too
 * (LINK_HEARTBEAT_TICKS = 100 ms, LINK_TIMEOUT_TICKS = 500 ms). On the AVR that is the
 * tick counter; the native board program supplies a wall clock, so its free-running
 * mode does not mistake fast virtual time for host silence.
 *
 * Everything is static (no malloc); see docs/firmware.md, "The link layer". */
#ifndef ARMLOOP_LINK_LINKLAYER_H
#define ARMLOOP_LINK_LINKLAYER_H

#include <stdint.h>

#include "armloop_model.h"

/* Codes, sizes and payload offsets: generated from the protocol table. */
#include "armloop_protocol.h"

/* BANNER board kind (LINK_BOARD_*): the ATmega328P build, or the native host build. */
#ifndef LINK_BOARD_KIND
#if defined(__AVR__)
#define LINK_BOARD_KIND LINK_BOARD_UNO
#else
#define LINK_BOARD_KIND LINK_BOARD_NATIVE
#endif
#endif

/* Timing in control ticks (rounded up, at least one tick). */
#define LINK_TICKS_OF_MS(ms) ((uint32_t)(((uint32_t)ARMLOOP_RATE_HZ * (ms) + 999u) / 1000u))
#define LINK_HEARTBEAT_TICKS LINK_TICKS_OF_MS(LINK_HEARTBEAT_MS)
#define LINK_TIMEOUT_TICKS LINK_TICKS_OF_MS(LINK_TIMEOUT_MS)
#define LINK_JOINTS_PERIOD_DEFAULT LINK_TICKS_OF_MS(LINK_JOINTS_PERIOD_MS)
#define LINK_STATUS_PERIOD_DEFAULT LINK_TICKS_OF_MS(LINK_STATUS_PERIOD_MS)
#define LINK_CREDITS_REPEAT_TICKS LINK_TICKS_OF_MS(LINK_CREDITS_REPEAT_MS)

/* Processor in the loop (PIL_STEP): inputs q_meas[n], q_des[n], qd_des[n], qdd_des[n]
 * (the armloop_inputs_t fields in order) and one control word: bits 0-7 mode, bits
 * 8-15 feed-forward flags, bit 16 reset the PIL controller state on q_meas before the
 * step. Outputs: duty[n], torque[n], ff[n]. Frames limit this to arms of <= 3 joints. */
#define LINK_PIL_INPUTS (4u * ARMLOOP_N_JOINTS + 1u)
#define LINK_PIL_OUTPUTS (3u * ARMLOOP_N_JOINTS)
#define LINK_PIL_SUPPORTED \
    (LINK_PIL_INPUTS <= LINK_PIL_STEP_MAX_ITEMS && LINK_PIL_OUTPUTS <= LINK_PIL_RESULT_MAX_ITEMS)

/* Platform hooks: the link layer's clock in control ticks (wraps), and the boot id.
 * AVR: the tick counter and an EEPROM boot counter (linklayer.c); native: the board
 * program. */
uint32_t link_platform_clock(void);
uint32_t link_platform_boot_id(void);

#endif
