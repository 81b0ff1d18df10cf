#include "stack.h"

#include <avr/io.h>

/* The linker's end of .noinit, which follows .bss: the heap would start
 * here. Not __bss_end: .noinit holds what a reset must not change (the boot
 * count, the watchdog's marker, the reset flags), and painting it would
 * destroy them. */
extern uint8_t __heap_start;

void stack_paint(void)
{
	/* Paint from the end of .bss up to 16 bytes below the current stack
	 * pointer (main's own frame and this call's). */
	uint8_t *p = &__heap_start;
	uint8_t *top = (uint8_t *)SP - 16;
	while (p < top)
		*p++ = STACK_PAINT;
}

uint16_t stack_unused(void)
{
	const uint8_t *p = &__heap_start;
	uint16_t n = 0;
	while (p <= (const uint8_t *)RAMEND && *p == STACK_PAINT) {
		p++;
		n++;
	}
	return n;
}
