#include "stack.h"

#include <avr/io.h>

extern uint8_t __bss_end; /* the linker's end of .bss: the heap would start here */

void stack_paint(void)
{
	/* Paint from the end of .bss up to 16 bytes below the current stack
	 * pointer (main's own frame and this call's). */
	uint8_t *p = &__bss_end;
	uint8_t *top = (uint8_t *)SP - 16;
	while (p < top)
		*p++ = STACK_PAINT;
}

uint16_t stack_unused(void)
{
	const uint8_t *p = &__bss_end;
	uint16_t n = 0;
	while (p <= (const uint8_t *)RAMEND && *p == STACK_PAINT) {
		p++;
		n++;
	}
	return n;
}
