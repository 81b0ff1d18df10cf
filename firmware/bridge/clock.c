#include "clock.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "config.h"

#if F_CPU != 16000000UL
#error "clock.c counts 0.5 us ticks: Timer1 at F_CPU / 8 needs a 16 MHz clock"
#endif

static volatile uint32_t overflows;
static volatile uint32_t ms;
volatile uint8_t clock_ms_ticked;

void clock_init(void)
{
	TCCR1A = 0;
	TCCR1B = _BV(CS11); /* F_CPU / 8 */
	TCNT1 = 0;
	OCR1A = 2000; /* 1 ms */
	TIFR1 = _BV(TOV1) | _BV(OCF1A);
	TIMSK1 = _BV(TOIE1) | _BV(OCIE1A);
}

ISR(TIMER1_OVF_vect)
{
	overflows++;
}

ISR(TIMER1_COMPA_vect)
{
	OCR1A += 2000;
	ms++;
	clock_ms_ticked = 1;
}

uint32_t clock_us(void)
{
	uint16_t ticks;
	uint32_t ovf;
	ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
	{
		ticks = TCNT1;
		ovf = overflows;
		/* An overflow that happened after interrupts went off and before
		 * TCNT1 was read is still pending: count it. */
		if ((TIFR1 & _BV(TOV1)) && ticks < 0x8000)
			ovf++;
	}
	return (ovf << 15) + (ticks >> 1);
}

uint32_t clock_ms(void)
{
	uint32_t v;
	ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
	{
		v = ms;
	}
	return v;
}
