#include "twi.h"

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

/* An idle bus has SDA high. Low means a slave is holding it (it was reset
 * or interrupted in the middle of a byte): recover before starting. */
static void bus_free(void)
{
	if (!(PINC & _BV(SDA_BIT)))
		recover();
}

uint8_t twi_write_reg16(uint8_t addr, uint8_t reg, uint16_t value)
{
	bus_free();
	uint8_t r = start((uint8_t)(addr << 1));
	if (r == TWI_OK)
		r = put(reg);
	if (r == TWI_OK)
		r = put((uint8_t)(value >> 8));
	if (r == TWI_OK)
		r = put((uint8_t)value);
	r = finish(r);
	return r;
}

uint8_t twi_read_reg16(uint8_t addr, uint8_t reg, uint16_t *value)
{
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
	return r;
}

uint8_t twi_write(uint8_t addr, const uint8_t *data, uint8_t n)
{
	bus_free();
	uint8_t r = start((uint8_t)(addr << 1));
	for (uint8_t i = 0; r == TWI_OK && i < n; i++)
		r = put(data[i]);
	r = finish(r);
	return r;
}

uint8_t twi_probe(uint8_t addr)
{
	bus_free();
	return finish(start((uint8_t)(addr << 1))) == TWI_OK;
}

uint8_t twi_read(uint8_t addr, uint8_t *data, uint8_t n)
{
	bus_free();
	uint8_t r = start((uint8_t)((addr << 1) | 1));
	for (uint8_t i = 0; r == TWI_OK && i < n; i++)
		r = get(i + 1 < n, &data[i]);
	r = finish(r);
	return r;
}

void twi_recover(void)
{
	recover();
}

#ifdef BRIDGE_TEST_HOOKS
void twi_test_begin(uint8_t addr, uint8_t byte)
{
	if (start((uint8_t)(addr << 1)) == TWI_OK)
		put(byte);
}
#endif
