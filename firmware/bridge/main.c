/*
 * bellows bridge firmware for the ATmega328P (Arduino Uno, Nano): the LDC1614
 * on I2C, four regulators through an MCP4728, the host on the UART, speaking
 * docs/bridge-protocol.md.
 *
 * The main loop does everything but stamp the data-ready edge and move
 * bytes, which interrupts do; it sleeps (idle mode) when there is nothing to
 * do, and the 1 ms timer interrupt wakes it for the watchdog and status
 * timers. The AVR watchdog runs in interrupt-then-reset mode: a loop that
 * stalls for 120 ms is interrupted wherever it stands, the interrupt puts the
 * outputs at rest (bridge.c, WDT_vect), and the next timeout resets the MCU;
 * bridge_init then vents the outputs before anything else.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>

#include "bridge.h"
#include "stack.h"

/* The reset flags as they were at reset, for the boot frame: MCUSR, and r2,
 * where Optiboot 4.6 and later hand over the MCUSR they cleared. In .noinit,
 * so that C's start-up code (which clears .bss) leaves them alone. */
uint8_t boot_mcusr __attribute__((section(".noinit")));
uint8_t boot_r2 __attribute__((section(".noinit")));

/* After a watchdog reset the watchdog stays on at its shortest period, and
 * WDRF must be cleared before it can be turned off: do both before C's
 * start-up code, which can take longer than 15 ms with a large .bss. r2 is
 * read first: .init2 only clears r1 and sets the stack pointer. */
void early_wdt_off(void) __attribute__((naked, used, section(".init3")));
void early_wdt_off(void)
{
	uint8_t r2;
	__asm__ __volatile__("mov %0, r2" : "=r"(r2));
	boot_r2 = r2;
	boot_mcusr = MCUSR;
	MCUSR = 0;
	wdt_disable();
}

int main(void)
{
	stack_paint();
	bridge_init();
	wdt_enable(WDTO_120MS);
	/* Interrupt first, reset at the next timeout: WDIE may be set at any
	 * time, and the hardware clears it when the interrupt is taken. */
	WDTCSR |= _BV(WDIE);
	for (;;) {
		wdt_reset();
		bridge_poll();
		/* Back to sleep after every interrupt that left nothing to do (a
		 * step of a set's I2C reads, a byte the UART sent): the millisecond
		 * tick makes bridge_busy true, so the watchdog is fed each ms. */
		cli();
		while (!bridge_busy()) {
			SMCR = _BV(SE); /* idle mode: SM2..0 = 000 */
			sei(); /* the instruction after SEI runs before any interrupt */
			sleep_cpu();
			SMCR = 0;
			cli();
		}
		sei();
	}
}
