/*
 * bellows bridge firmware for the ATmega328P (Arduino Uno, Nano): the LDC1614
 * on I2C, four regulators through an MCP4728, the host on the UART, speaking
 * docs/bridge-protocol.md.
 *
 * The main loop does everything but stamp the data-ready edge and move
 * bytes, which interrupts do; it sleeps (idle mode) when there is nothing to
 * do, and the 1 ms timer interrupt wakes it for the watchdog and status
 * timers. The AVR watchdog resets the MCU if the loop stalls for 120 ms, and
 * bridge_init puts the outputs in their safe state before anything else.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>

#include "bridge.h"
#include "stack.h"

/* After a watchdog reset the watchdog stays on at its shortest period, and
 * WDRF must be cleared before it can be turned off: do both before C's
 * start-up code, which can take longer than 15 ms with a large .bss. */
void early_wdt_off(void) __attribute__((naked, used, section(".init3")));
void early_wdt_off(void)
{
	MCUSR = 0;
	wdt_disable();
}

int main(void)
{
	stack_paint();
	bridge_init();
	wdt_enable(WDTO_120MS);
	for (;;) {
		wdt_reset();
		bridge_poll();
		cli();
		if (!bridge_busy()) {
			SMCR = _BV(SE); /* idle mode: SM2..0 = 000 */
			sei(); /* the instruction after SEI runs before any interrupt */
			sleep_cpu();
			SMCR = 0;
		}
		sei();
	}
}
