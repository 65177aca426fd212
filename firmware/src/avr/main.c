/* Boot and main loop.
 *
 * Boot: MCUSR is saved and cleared and the watchdog switched off in .init3, before
 * the C runtime starts (a watchdog left running by a bootloader or by a watchdog
 * reset would otherwise reset the board over and over); then the HAL, the safety
 * state, the link and Timer1 are set up, interrupts enabled, and the watchdog
 * started. The first tick with every sensor read holds the measured pose.
 *
 * Main loop: polls the link hook; the watchdog is fed only when the control tick
 * has advanced since the last feed, so a hung main loop and a dead tick both end in
 * a watchdog reset (reported as fault WATCHDOG_RESET after the boot). */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>

#include "hal.h"
#include "runtime.h"
#include "timer.h"

#ifndef RT_WATCHDOG_TIMEOUT
#define RT_WATCHDOG_TIMEOUT WDTO_250MS
#endif

/* MCUSR at reset: 1 power-on, 2 external, 4 brown-out, 8 watchdog. */
uint8_t rt_reset_cause __attribute__((section(".noinit")));

void rt_early_init(void) __attribute__((naked, used, section(".init3")));
void rt_early_init(void)
{
    rt_reset_cause = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

/* Defaults until the link layer provides its own. */
__attribute__((weak)) void rt_link_init(void)
{
}

__attribute__((weak)) void rt_link_poll(void)
{
}

int main(void)
{
    uint32_t fed = 0;

    hal_init();
    rt_safety_init(rt_reset_cause);
    rt_link_init();
    timer_init();
    sei();
    wdt_enable(RT_WATCHDOG_TIMEOUT);

    for (;;) {
        uint32_t now;
        rt_link_poll();
        cli();
        now = rt_tick_count;
        sei();
        if (now != fed) {
            fed = now;
            wdt_reset();
        }
    }
}
