/*
 * The I2C master: hardware TWI at 400 kHz, polled, with a timeout on every
 * step so that a stuck bus cannot hang the bridge, and the bus recovery of
 * the I2C specification (UM10204 §3.1.16): nine clocks on SCL, then STOP.
 */
#ifndef BRIDGE_TWI_H
#define BRIDGE_TWI_H

#include <stdint.h>

#define TWI_OK 0
#define TWI_NACK 1    /* the address or a byte was not acknowledged */
#define TWI_TIMEOUT 2 /* a step did not finish: the bus was recovered */

void twi_init(void);

/* A 16-bit register, MSB first: S addr+W reg D[15:8] D[7:0] P. */
uint8_t twi_write_reg16(uint8_t addr, uint8_t reg, uint16_t value);

/* S addr+W reg Sr addr+R D[15:8] D[7:0] P. */
uint8_t twi_read_reg16(uint8_t addr, uint8_t reg, uint16_t *value);

/* S addr+W data... P. */
uint8_t twi_write(uint8_t addr, const uint8_t *data, uint8_t n);

/* S addr+W P: whether a device acknowledges `addr`. */
uint8_t twi_probe(uint8_t addr);

/* S addr+R data... P: n bytes, each acknowledged but the last. */
uint8_t twi_read(uint8_t addr, uint8_t *data, uint8_t n);

/* Abandons whatever transfer was under way and frees the bus (nine clocks
 * and a STOP), then turns the TWI back on: for the watchdog interrupt,
 * which may land in the middle of a transfer. */
void twi_recover(void);

#ifdef BRIDGE_TEST_HOOKS
/* START, SLA+W and one byte, and nothing after: a transfer left open. */
void twi_test_begin(uint8_t addr, uint8_t byte);
#endif

/* Reads `n` 16-bit registers of the device at `addr` in the background, one
 * transaction each (S addr+W reg Sr addr+R D[15:8] D[7:0] P), driven by the
 * TWI interrupt, so that the CPU sleeps through the bus time. Call only with
 * the TWI idle (twi_idle). The end of
 * each odd-numbered read (the MSB reads of a set) is stamped with TCNT1
 * (0.5 us ticks) into stamps[i / 2]. Returns TWI_OK once started. Nothing
 * else may use the TWI until twi_async_poll says it is done. */
uint8_t twi_async_begin(uint8_t addr, const uint8_t *regs, uint16_t *values, uint8_t n, uint16_t *stamps);

/* TWI_BUSY while the reads run; then TWI_OK, TWI_NACK, or TWI_TIMEOUT (a
 * step that did not finish: the transfer is abandoned and the bus
 * recovered). Call from the main loop. */
#define TWI_BUSY 0xFF
uint8_t twi_async_poll(void);

/* Whether background reads are under way (the interrupt has not finished them). */
uint8_t twi_async_running(void);

/* Whether nobody uses the TWI: no background reads, no transfer of the main
 * loop's (the synchronous functions above wait for background reads to end
 * before they start). For the INTB interrupt, which starts a set's reads. */
uint8_t twi_idle(void);

/* Forgets any transfer under way, the TWI off: for the watchdog interrupt,
 * which may land in the middle of one and never returns into it. */
void twi_abandon(void);

/* The first read's length, START to STOP, in Timer1 ticks (0.5 us). */
extern uint16_t twi_async_first_ticks;

/* Bus recoveries so far (each nine clocks and a STOP), after a step timed
 * out or when SDA was held low before a START. The bridge reports every new
 * one in an Error I2C_BUS_RECOVERED frame. */
extern uint16_t twi_recoveries;

#endif
