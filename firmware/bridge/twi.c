#include "twi.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/delay.h>
#include <util/twi.h>

#include "config.h"

uint16_t twi_recoveries;

#define SDA_BIT PC4
#define SCL_BIT PC5

void twi_init(void)
{
	/* Internal pull-ups as a fallback; the board has 4.7 k to 3.3 V. */
	DDRC &= (uint8_t)~(_BV(SDA_BIT) | _BV(SCL_BIT));
	PORTC |= _BV(SDA_BIT) | _BV(SCL_BIT);
	TWSR = 0; /* prescaler 1 */
	TWBR = (uint8_t)((F_CPU / TWI_HZ - 16) / 2);
	TWCR = _BV(TWEN);
}

/* Nine clocks on SCL with the TWI off, SDA released, then a STOP (SDA low
 * to high while SCL is high), then the TWI back on. A slave that was holding
 * SDA low in the middle of a byte finishes it and lets go. */
static void recover(void)
{
	TWCR = 0;
	DDRC &= (uint8_t)~_BV(SDA_BIT); /* SDA released (input, pulled up) */
	PORTC |= _BV(SDA_BIT);
	PORTC |= _BV(SCL_BIT);
	DDRC |= _BV(SCL_BIT);
	for (uint8_t i = 0; i < 9; i++) {
		PORTC &= (uint8_t)~_BV(SCL_BIT);
		_delay_us(5);
		PORTC |= _BV(SCL_BIT);
		_delay_us(5);
	}
	/* STOP: SDA low while SCL is low, SCL high, then SDA high. */
	PORTC &= (uint8_t)~_BV(SCL_BIT);
	PORTC &= (uint8_t)~_BV(SDA_BIT);
	DDRC |= _BV(SDA_BIT);
	_delay_us(5);
	PORTC |= _BV(SCL_BIT);
	_delay_us(5);
	DDRC &= (uint8_t)~_BV(SDA_BIT);
	PORTC |= _BV(SDA_BIT);
	_delay_us(5);
	DDRC &= (uint8_t)~_BV(SCL_BIT);
	twi_recoveries++;
	twi_init();
}

/* Timeouts read Timer1 directly (0.5 us a tick, see clock.c): a 16-bit
 * difference wraps correctly, and costs a few cycles a poll, where the full
 * 32-bit clock_us() would add microseconds to every byte. */
#define TIMEOUT_TICKS ((uint16_t)(TWI_STEP_TIMEOUT_US * 2))

/* Waits for TWINT; returns the status bits, or 0xFF after a timeout. */
static uint8_t wait(void)
{
	uint16_t t0 = TCNT1;
	while (!(TWCR & _BV(TWINT))) {
		if ((uint16_t)(TCNT1 - t0) > TIMEOUT_TICKS)
			return 0xFF;
	}
	return TW_STATUS;
}

static void stop(void)
{
	TWCR = _BV(TWINT) | _BV(TWEN) | _BV(TWSTO);
	uint16_t t0 = TCNT1;
	while ((TWCR & _BV(TWSTO)) && (uint16_t)(TCNT1 - t0) <= TIMEOUT_TICKS) {
	}
}

/* START (or repeated START) and the address byte. */
static uint8_t start(uint8_t sla)
{
	TWCR = _BV(TWINT) | _BV(TWSTA) | _BV(TWEN);
	uint8_t s = wait();
	if (s == 0xFF)
		return TWI_TIMEOUT;
	if (s != TW_START && s != TW_REP_START)
		return TWI_NACK; /* arbitration lost or a bus error */
	TWDR = sla;
	TWCR = _BV(TWINT) | _BV(TWEN);
	s = wait();
	if (s == 0xFF)
		return TWI_TIMEOUT;
	/* simavr 1.6 reports SLA+W as 0x28 (data ACK) instead of 0x18: both mean
	 * the address was acknowledged (docs/firmware.md, "simavr"). */
	if (s == TW_MT_SLA_ACK || s == TW_MR_SLA_ACK || s == TW_MT_DATA_ACK)
		return TWI_OK;
	return TWI_NACK;
}

static uint8_t put(uint8_t b)
{
	TWDR = b;
	TWCR = _BV(TWINT) | _BV(TWEN);
	uint8_t s = wait();
	if (s == 0xFF)
		return TWI_TIMEOUT;
	return s == TW_MT_DATA_ACK ? TWI_OK : TWI_NACK;
}

static uint8_t get(uint8_t ack, uint8_t *b)
{
	TWCR = (uint8_t)(_BV(TWINT) | _BV(TWEN) | (ack ? _BV(TWEA) : 0));
	uint8_t s = wait();
	if (s == 0xFF)
		return TWI_TIMEOUT;
	*b = TWDR;
	return TWI_OK;
}

/* Ends a transaction: STOP after success or a NACK, recovery after a
 * timeout. */
static uint8_t finish(uint8_t r)
{
	if (r == TWI_TIMEOUT)
		recover();
	else
		stop();
	return r;
}

/* --- who owns the TWI ------------------------------------------------------ */

static volatile uint8_t a_running; /* the interrupt owns the TWI */
static volatile uint8_t a_pending; /* finished, not yet collected by twi_async_poll */
static volatile uint8_t a_result;
static volatile uint16_t a_last_step; /* TCNT1 when the last step began */
static volatile uint8_t sync_busy;    /* the main loop owns the TWI */

/* Takes the TWI for a transfer of the main loop's: once a set's background
 * reads (which the INTB interrupt may have started) are done, or abandoned
 * when a step of theirs has not finished within the step timeout. */
static void sync_begin(void)
{
	for (;;) {
		cli();
		if (!a_running) {
			sync_busy = 1;
			sei();
			return;
		}
		uint16_t last = a_last_step;
		sei();
		if ((uint16_t)(TCNT1 - last) > TIMEOUT_TICKS) {
			cli();
			TWCR = 0;
			a_running = 0;
			a_result = TWI_TIMEOUT;
			a_pending = 1;
			sync_busy = 1;
			sei();
			recover();
			return;
		}
	}
}

static uint8_t sync_end(uint8_t r)
{
	sync_busy = 0;
	return r;
}

uint8_t twi_idle(void)
{
	return !sync_busy && !a_running;
}

void twi_abandon(void)
{
	TWCR = 0;
	a_running = 0;
	sync_busy = 0;
}

/* An idle bus has SDA high. Low means a slave is holding it (it was reset
 * or interrupted in the middle of a byte): recover before starting. */
static void bus_free(void)
{
	if (!(PINC & _BV(SDA_BIT)))
		recover();
}

uint8_t twi_write_reg16(uint8_t addr, uint8_t reg, uint16_t value)
{
	sync_begin();
	bus_free();
	uint8_t r = start((uint8_t)(addr << 1));
	if (r == TWI_OK)
		r = put(reg);
	if (r == TWI_OK)
		r = put((uint8_t)(value >> 8));
	if (r == TWI_OK)
		r = put((uint8_t)value);
	r = finish(r);
	return sync_end(r);
}

uint8_t twi_read_reg16(uint8_t addr, uint8_t reg, uint16_t *value)
{
	sync_begin();
	bus_free();
	uint8_t hi = 0, lo = 0;
	uint8_t r = start((uint8_t)(addr << 1));
	if (r == TWI_OK)
		r = put(reg);
	if (r == TWI_OK)
		r = start((uint8_t)((addr << 1) | 1));
	if (r == TWI_OK)
		r = get(1, &hi);
	if (r == TWI_OK)
		r = get(0, &lo);
	r = finish(r);
	*value = (uint16_t)((uint16_t)hi << 8 | lo);
	return sync_end(r);
}

uint8_t twi_write(uint8_t addr, const uint8_t *data, uint8_t n)
{
	sync_begin();
	bus_free();
	uint8_t r = start((uint8_t)(addr << 1));
	for (uint8_t i = 0; r == TWI_OK && i < n; i++)
		r = put(data[i]);
	r = finish(r);
	return sync_end(r);
}

uint8_t twi_probe(uint8_t addr)
{
	sync_begin();
	bus_free();
	return sync_end(finish(start((uint8_t)(addr << 1)))) == TWI_OK;
}

uint8_t twi_read(uint8_t addr, uint8_t *data, uint8_t n)
{
	sync_begin();
	bus_free();
	uint8_t r = start((uint8_t)((addr << 1) | 1));
	for (uint8_t i = 0; r == TWI_OK && i < n; i++)
		r = get(i + 1 < n, &data[i]);
	r = finish(r);
	return sync_end(r);
}

void twi_recover(void)
{
	recover();
}

/* --- background reads, driven by the TWI interrupt ----------------------- */

uint16_t twi_async_first_ticks;

static uint8_t a_sla;
static const uint8_t *a_regs;
static uint16_t *a_values;
static uint16_t *a_stamps;
static uint8_t a_n, a_i, a_state, a_hi;
static uint16_t a_t0;

#define GO (_BV(TWINT) | _BV(TWEN) | _BV(TWIE))

uint8_t twi_async_begin(uint8_t addr, const uint8_t *regs, uint16_t *values, uint8_t n, uint16_t *stamps)
{
	bus_free();
	a_sla = (uint8_t)(addr << 1);
	a_regs = regs;
	a_values = values;
	a_stamps = stamps;
	a_n = n;
	a_i = 0;
	a_state = 0;
	a_pending = 0;
	a_t0 = TCNT1;
	a_last_step = a_t0;
	a_running = 1;
	TWCR = GO | _BV(TWSTA);
	return TWI_OK;
}

uint8_t twi_async_running(void)
{
	return a_running;
}

uint8_t twi_async_poll(void)
{
	if (a_pending) {
		a_pending = 0;
		return a_result;
	}
	if (!a_running)
		return TWI_OK;
	uint16_t last;
	cli();
	last = a_last_step;
	uint8_t running = a_running;
	sei();
	if (running && (uint16_t)(TCNT1 - last) > TIMEOUT_TICKS) {
		/* A step that never finished: a stuck bus. */
		TWCR = 0;
		a_running = 0;
		recover();
		return TWI_TIMEOUT;
	}
	if (!running && a_pending) {
		a_pending = 0;
		return a_result;
	}
	return TWI_BUSY;
}

static void a_finish(uint8_t r)
{
	a_result = r;
	a_running = 0;
	a_pending = 1;
}

ISR(TWI_vect)
{
	uint8_t s = TW_STATUS;
	a_last_step = TCNT1;
	switch (a_state) {
	case 0: /* START done: the address, to write */
		if (s != TW_START && s != TW_REP_START)
			break;
		TWDR = a_sla;
		TWCR = GO;
		a_state = 1;
		return;
	case 1: /* SLA+W acknowledged (simavr 1.6 says 0x28): the pointer */
		if (s != TW_MT_SLA_ACK && s != TW_MT_DATA_ACK)
			break;
		TWDR = a_regs[a_i];
		TWCR = GO;
		a_state = 2;
		return;
	case 2: /* pointer acknowledged: repeated START */
		if (s != TW_MT_DATA_ACK)
			break;
		TWCR = GO | _BV(TWSTA);
		a_state = 3;
		return;
	case 3: /* Sr done: the address, to read */
		if (s != TW_REP_START && s != TW_START)
			break;
		TWDR = (uint8_t)(a_sla | 1);
		TWCR = GO;
		a_state = 4;
		return;
	case 4: /* SLA+R acknowledged: the high byte, acknowledged */
		if (s != TW_MR_SLA_ACK)
			break;
		TWCR = GO | _BV(TWEA);
		a_state = 5;
		return;
	case 5: /* high byte in: the low byte, not acknowledged */
		if (s != TW_MR_DATA_ACK)
			break;
		a_hi = TWDR;
		TWCR = GO;
		a_state = 6;
		return;
	case 6: { /* low byte in: STOP, then the next register */
		if (s != TW_MR_DATA_NACK)
			break;
		a_values[a_i] = (uint16_t)((uint16_t)a_hi << 8 | TWDR);
		TWCR = _BV(TWINT) | _BV(TWEN) | _BV(TWSTO);
		uint16_t now = TCNT1;
		if (a_i == 0)
			twi_async_first_ticks = (uint16_t)(now - a_t0);
		if (a_i & 1)
			a_stamps[a_i >> 1] = now;
		a_i++;
		if (a_i >= a_n) {
			a_finish(TWI_OK);
			return;
		}
		/* The STOP takes t_SU;STO (0.6 us at 400 kHz): wait it out here. */
		uint16_t t0 = TCNT1;
		while ((TWCR & _BV(TWSTO)) && (uint16_t)(TCNT1 - t0) <= TIMEOUT_TICKS) {
		}
		a_state = 0;
		TWCR = GO | _BV(TWSTA);
		return;
	}
	default:
		break;
	}
	/* A NACK or an unexpected state: STOP, and say so. */
	TWCR = _BV(TWINT) | _BV(TWEN) | _BV(TWSTO);
	a_finish(TWI_NACK);
}

#ifdef BRIDGE_TEST_HOOKS
void twi_test_begin(uint8_t addr, uint8_t byte)
{
	if (start((uint8_t)(addr << 1)) == TWI_OK)
		put(byte);
}
#endif
