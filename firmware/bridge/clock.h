/*
 * The bridge clock: Timer1 free-running at F_CPU / 8 (0.5 us a tick), its
 * overflows counted in an interrupt, read as microseconds that wrap at 2^32
 * (71.6 minutes) as the protocol's time_us does. A compare interrupt every
 * millisecond wakes the main loop for the watchdog and status timers.
 */
#ifndef BRIDGE_CLOCK_H
#define BRIDGE_CLOCK_H

#include <stdint.h>

void clock_init(void);

/* Microseconds since reset. Callable with interrupts on or off (it is also
 * read in the INTB interrupt). */
uint32_t clock_us(void);

/* Milliseconds since reset, from the compare interrupt. */
uint32_t clock_ms(void);

/* Set by the compare interrupt every millisecond; the main loop clears it
 * when it has run its timers. A byte, so that asking costs nothing. */
extern volatile uint8_t clock_ms_ticked;

#endif
