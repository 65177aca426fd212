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

#define LINK_PROTOCOL_VERSION 1u

/* BANNER board kind: 1 ATmega328P, 2 native host build, 3 simavr. */
#ifndef LINK_BOARD_KIND
#if defined(__AVR__)
#define LINK_BOARD_KIND 1u
#else
#define LINK_BOARD_KIND 2u
#endif
#endif

/* Message types (docs/protocol.md section 2). */
#define LINK_MSG_HELLO 0x01u
#define LINK_MSG_HEARTBEAT 0x02u
#define LINK_MSG_ESTOP 0x03u
#define LINK_MSG_PIECE 0x10u
#define LINK_MSG_START 0x11u
#define LINK_MSG_STOP 0x12u
#define LINK_MSG_LIMP 0x13u
#define LINK_MSG_CLEAR_FAULT 0x14u
#define LINK_MSG_TELEMETRY_RATE 0x15u
#define LINK_MSG_PIL_STEP 0x16u
#define LINK_MSG_BANNER 0x81u
#define LINK_MSG_ACK 0x82u
#define LINK_MSG_NAK 0x83u
#define LINK_MSG_BOARD_HEARTBEAT 0x84u
#define LINK_MSG_STATUS 0x85u
#define LINK_MSG_JOINTS 0x86u
#define LINK_MSG_FAULT 0x87u
#define LINK_MSG_PIL_RESULT 0x88u

/* ACK status and NAK reasons (docs/protocol.md section 5). */
#define LINK_ACK_OK 0u
#define LINK_ACK_BAD_MESSAGE 1u
#define LINK_ACK_BAD_STATE 2u
#define LINK_ACK_BAD_PIECE 3u
#define LINK_ACK_DISCONTINUOUS 4u
#define LINK_ACK_NOT_AT_START 5u
#define LINK_ACK_BAD_CONFIRM 6u
#define LINK_NAK_GAP 1u
#define LINK_NAK_QUEUE_FULL 2u
#define LINK_NAK_NO_SESSION 3u

/* Timing in control ticks (rounded up, at least one tick). */
#define LINK_TICKS_OF_MS(ms) ((uint32_t)(((uint32_t)ARMLOOP_RATE_HZ * (ms) + 999u) / 1000u))
#define LINK_HEARTBEAT_TICKS LINK_TICKS_OF_MS(100u)
#define LINK_TIMEOUT_TICKS LINK_TICKS_OF_MS(500u)
#define LINK_JOINTS_PERIOD_DEFAULT LINK_TICKS_OF_MS(20u)
#define LINK_STATUS_PERIOD_DEFAULT LINK_TICKS_OF_MS(100u)

/* Processor in the loop (PIL_STEP): inputs q_meas[n], q_des[n], qd_des[n], qdd_des[n]
 * (the armloop_inputs_t fields in order) and one control word: bits 0-7 mode, bits
 * 8-15 feed-forward flags, bit 16 reset the PIL controller state on q_meas before the
 * step. Outputs: duty[n], torque[n], ff[n]. Frames limit this to arms of <= 3 joints. */
#define LINK_PIL_INPUTS (4u * ARMLOOP_N_JOINTS + 1u)
#define LINK_PIL_OUTPUTS (3u * ARMLOOP_N_JOINTS)
#define LINK_PIL_RESET 0x10000UL
#define LINK_PIL_SUPPORTED (LINK_PIL_INPUTS <= 14u && LINK_PIL_OUTPUTS <= 13u)

/* Platform hooks: the link layer's clock in control ticks (wraps), and the boot id.
 * AVR: the tick counter and an EEPROM boot counter (linklayer.c); native: the board
 * program. */
uint32_t link_platform_clock(void);
uint32_t link_platform_boot_id(void);

#endif
