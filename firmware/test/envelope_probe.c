/* The envelope check (runtime/envelope.c) over a table of slots, natively or on the AVR:
 * hil/envelope_check.py renders gen/envelope_cases.inc, runs this program and compares
 * every answer with the integer reference (armloop.codegen.envelope).
 *
 * Each case is a whole slot (every joint's piece) and whether it continues the previous
 * accepted one; an accepted slot's ends become the next one's start (rt_env_accept), as
 * the link layer does at commit. Output per case: u8 status, u8 refused joint, u16
 * refused state (0 when accepted); then 'E'. Little-endian. Native: to stdout; AVR: on
 * UART0 (probe_io.h). */
#include <stdint.h>
#include <string.h>

#include "armloop_model.h"
#include "board_rom.h"
#include "envelope.h"
#include "pieces.h"
#include "queue.h"

typedef struct {
    uint16_t ticks;
    uint8_t degree;
    uint8_t continues;
    int64_t d[ARMLOOP_N_JOINTS][PIECES_MAX_DEGREE + 1];
} env_case_t;

#include "envelope_cases.inc" /* static const env_case_t env_cases[] BOARD_ROM */
#define N_CASES (sizeof env_cases / sizeof env_cases[0])

#if defined(__AVR__)
#include "probe_io.h"
#define OUT_INIT() probe_uart_init()
#define OUT(p, n) tx_bytes((p), (n))
#define OUT_END() probe_finish()
#else
#include <stdio.h>
#define OUT_INIT() ((void)0)
#define OUT(p, n) fwrite((p), 1, (n), stdout)
#define OUT_END() (putchar('E'), fflush(stdout))
#endif

static rt_slot_t slot;
static env_case_t c;

int main(void)
{
    uint16_t i;
    OUT_INIT();
    for (i = 0; i < N_CASES; i++) {
        uint8_t j, status, joint = 0;
        uint16_t tick = 0;
        board_rom_copy(&c, &env_cases[i], sizeof c);
        for (j = 0; j < ARMLOOP_N_JOINTS; j++) {
            pieces_fd_load(&slot.joint[j], c.d[j], c.degree);
        }
        slot.ticks = c.ticks;
        rt_env_begin(&slot, 0, ARMLOOP_N_JOINTS, c.continues);
        while ((status = rt_env_run()) == RT_ENV_BUSY) {
        }
        if (status == 0) {
            rt_env_accept();
        } else {
            joint = rt_env_refused_joint();
            tick = rt_env_refused_tick();
        }
        OUT(&status, 1);
        OUT(&joint, 1);
        OUT(&tick, 2);
    }
    OUT_END();
    return 0;
}
