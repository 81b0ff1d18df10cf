/*
 * The bridge: the protocol's commands, streaming on the LDC1614's INTB edge,
 * the regulator outputs and their watchdog. main.c only calls these.
 */
#ifndef BRIDGE_BRIDGE_H
#define BRIDGE_BRIDGE_H

#include <stdint.h>

/* Puts the outputs in their safe state first, then sets up the UART, the
 * clock, the TWI and INT0. */
void bridge_init(void);

/* One turn of the main loop: the pending set, received bytes, timers. */
void bridge_poll(void);

/* Whether anything is waiting that bridge_poll would do now (the main loop
 * sleeps otherwise, with interrupts off when this is asked). */
uint8_t bridge_busy(void);

#endif
