/* Native stand-in for <avr/wdt.h>: there is no watchdog on the host. */
#ifndef ARMLOOP_NATIVE_AVR_WDT_H
#define ARMLOOP_NATIVE_AVR_WDT_H

#define WDTO_250MS 4
#define wdt_enable(t) ((void)(t))
#define wdt_disable() ((void)0)
#define wdt_reset() ((void)0)

#endif
