#include "bridge.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>

#include "clock.h"
#include "config.h"
#include "protocol.h"
#include "twi.h"
#include "uart.h"

/* LDC1614 registers the bridge itself reads (the host owns the rest). */
#define LDC_STATUS 0x18
#define LDC_DATA_MSB(ch) ((uint8_t)(2 * (ch)))
#define LDC_DATA_LSB(ch) ((uint8_t)(2 * (ch) + 1))

/* INTB on PD2 (INT0). */
#define INTB_LOW() (!(PIND & _BV(PD2)))

/* --- state --------------------------------------------------------------- */

static uint8_t chip_address = LDC_ADDRESS_LOW;

static uint8_t streaming;
static uint32_t period_us;
static uint32_t dwell_ns;

/* The data-ready edge, stamped in the INT0 interrupt. */
static volatile uint8_t edge_pending;
static volatile uint32_t edge_us;
/* The same edge in Timer1 ticks (0.5 us), for the cheap 16-bit lateness
 * sums of a set read within 32 ms of it. */
static volatile uint16_t edge_ticks;
/* NO_DATA_READY_PERIODS set periods, us: set at the stream's start, so that
 * the millisecond timer compares instead of dividing. */
static uint32_t no_drdy_after_us;
/* The pending edge was found by INTB's level, not stamped in the interrupt:
 * its set is of unknown age, and the sample is flagged MISSED_EDGE. */
static uint8_t edge_unstamped;
/* Written by the INTB interrupt too, when it starts a set's reads. */
static volatile uint32_t last_edge_us;
static uint8_t no_drdy_reported;
static uint32_t sample_seq;

static uint16_t outputs[4];
static uint16_t wd_timeout_ms = WATCHDOG_DEFAULT_MS;
static uint16_t wd_safe[4];
static uint32_t wd_last_heard_ms;
static uint8_t wd_tripped;
/* The output watchdog ran out during a set's reads: it trips as they end. */
static uint8_t wd_due;

static uint32_t overflows;
/* What a scope would show (Status): INT0 interrupts, the shortest STATUS
 * read in Timer1 ticks over the last status interval (the bus's own speed:
 * other interrupts and the host's commands only ever lengthen a read), and
 * the longest edge-to-last-read since the last status. */
static volatile uint32_t int0_edges;
static uint16_t register_read_ticks;
static uint16_t register_read_min_ticks;
static uint16_t edge_to_last_read_max_us;
static uint16_t i2c_errors;
static uint16_t rx_errors;
static uint16_t reported_recoveries;
static uint32_t next_status_ms;

/* The regulators' monitor outputs on ADC0..ADC3, scaled to 16 bits, one
 * channel converted per millisecond (a conversion takes 104 us at the ADC's
 * 125 kHz clock). */
static uint16_t monitors[4];
static uint8_t adc_channel;
static uint32_t last_i2c_report_ms;

/* The frame being received, COBS-encoded, up to its 0x00. */
static uint8_t rx_buf[RX_FRAME_MAX];
static uint8_t rx_len;
static uint8_t rx_overlong;

/* --- boot ---------------------------------------------------------------- */

/* What main.c's .init3 code saved before it cleared MCUSR. */
extern uint8_t boot_mcusr;
extern uint8_t boot_r2;

/* RAM that no reset but power-on changes (.noinit): the boot count, valid
 * while boot_magic holds its value, and the marker the watchdog interrupt
 * leaves before the reset it lets happen. */
#define BOOT_MAGIC 0xB311u
#define WDT_MARKER 0xA5u
static uint16_t boot_magic __attribute__((section(".noinit")));
static uint16_t boot_count __attribute__((section(".noinit")));
static volatile uint8_t wdt_marker __attribute__((section(".noinit")));

/* MCUSR's flags */
#define FLAG_PORF 0x01
#define FLAG_EXTRF 0x02
#define FLAG_BORF 0x04
#define FLAG_WDRF 0x08

/* The reset flags: MCUSR if the bootloader left them there, else r2 if it
 * handed them over (Optiboot 4.6+). r2 after a reset with no bootloader is
 * whatever the last program left, so a value with bits beyond MCUSR's four
 * is not taken for flags. */
static uint8_t boot_flags(void)
{
	if (boot_mcusr & 0x0F)
		return boot_mcusr & 0x0F;
	if (boot_r2 && !(boot_r2 & 0xF0))
		return boot_r2;
	return 0;
}

static void send_boot(void)
{
	uint8_t flags = boot_flags();
	uint8_t cause;
	uint8_t ram_valid = boot_magic == BOOT_MAGIC && !(flags & FLAG_PORF);
	if (flags & FLAG_PORF)
		cause = RESET_POWER_ON;
	else if (ram_valid && wdt_marker == WDT_MARKER)
		cause = RESET_WATCHDOG_FIRMWARE;
	else if (flags & FLAG_BORF)
		cause = RESET_BROWN_OUT;
	else if (flags & FLAG_WDRF)
		cause = RESET_WATCHDOG;
	else if (flags & FLAG_EXTRF)
		cause = RESET_EXTERNAL;
	else
		cause = RESET_UNKNOWN;
	if (!ram_valid) {
		boot_magic = BOOT_MAGIC;
		boot_count = 0;
	}
	boot_count++;
	wdt_marker = 0;
	uint8_t p[8];
	p[0] = PROTOCOL_VERSION;
	p[1] = FIRMWARE_MAJOR;
	p[2] = FIRMWARE_MINOR;
	p[3] = FIRMWARE_PATCH;
	p[4] = cause;
	p[5] = flags;
	put_u16(p + 6, boot_count);
	uart_send(MSG_BOOT, p, sizeof p);
}

/* --- outputs ------------------------------------------------------------- */

/* MCP4728 Fast Write: two bytes a channel, 0 0 PD1 PD0 D11..D8 then D7..D0,
 * channels A..D in order (MCP4728 datasheet §5.6.1). The protocol's 16-bit
 * counts (65 535 = full scale) become 12-bit codes by their top 12 bits. */
static uint8_t dac_write(const uint16_t counts[4])
{
	uint8_t b[8];
	for (uint8_t ch = 0; ch < 4; ch++) {
		uint16_t code = counts[ch] >> 4;
		b[2 * ch] = (uint8_t)((code >> 8) & 0x0F);
		b[2 * ch + 1] = (uint8_t)code;
	}
	return twi_write(DAC_ADDRESS, b, sizeof b);
}

/* The same, tried up to DAC_WRITE_TRIES times: for the writes nobody is
 * waiting on to retry (the boot write, the watchdogs'). */
static uint8_t dac_write_tried(const uint16_t counts[4])
{
	uint8_t r = TWI_NACK;
	for (uint8_t i = 0; i < DAC_WRITE_TRIES && r != TWI_OK; i++)
		r = dac_write(counts);
	return r;
}

/* Any other command to the DAC, tried the same way. */
static uint8_t dac_command(const uint8_t *b, uint8_t n)
{
	uint8_t r = TWI_NACK;
	for (uint8_t i = 0; i < DAC_WRITE_TRIES && r != TWI_OK; i++)
		r = twi_write(DAC_ADDRESS, b, n);
	return r;
}

/* The MCP4728's commands (DS22187E §5.6): the internal 2.048 V reference and
 * gain 2 on all four channels, so that full scale is 4.096 V whatever the
 * USB rail (VDD) is, and normal mode (no power-down) on all four. */
static const uint8_t DAC_VREF_INTERNAL[1] = { 0x8F };
static const uint8_t DAC_GAIN_2[1] = { 0xCF };
static const uint8_t DAC_PD_NORMAL[2] = { 0xA0, 0x00 };
/* Each channel's register as the set-up leaves it: VREF 1, PD 00, gain 1,
 * code 0 (upper byte VREF PD1 PD0 Gx D11..D8). */
#define DAC_UPPER_VENTED 0x90

/* The 24 bytes of the last read-back: per channel, the input register and
 * the EEPROM, each a status byte and two register bytes. */
static uint8_t dac_state[24];

/* What the read-back says against the set-up: ERR_DAC's detail bits (0 if
 * the set-up took). `codes` checks the input codes are 0 too. */
static uint16_t dac_check(uint8_t eeprom, uint8_t codes)
{
	uint16_t bad = 0;
	if (twi_read(DAC_ADDRESS, dac_state, sizeof dac_state) != TWI_OK)
		return 1u << 4;
	for (uint8_t ch = 0; ch < 4; ch++) {
		for (uint8_t e = 0; e <= eeprom; e++) {
			const uint8_t *r = dac_state + 6 * ch + 3 * e;
			if (!(r[1] & 0x80))
				bad |= e ? 1u << 5 : 1u << 0;
			if (!(r[1] & 0x10))
				bad |= e ? 1u << 5 : 1u << 1;
			if (r[1] & 0x60)
				bad |= e ? 1u << 5 : 1u << 2;
			if ((codes || e) && ((r[1] & 0x0F) || r[2]))
				bad |= e ? 1u << 5 : 1u << 3;
		}
	}
	return bad;
}

/* At every boot, the DAC is set up, not trusted: the vented codes first
 * (Fast Write, normal mode), so that a part whose EEPROM holds other codes
 * stops driving them at once; then the reference, the gain and the
 * power-down bits explicitly; then the part is read back. Returns ERR_DAC's
 * detail, 0 when all of it took. */
static uint16_t dac_setup(void)
{
	uint16_t bad = 0;
	if (dac_write_tried(wd_safe) != TWI_OK)
		bad |= 1u << 3;
	if (dac_command(DAC_VREF_INTERNAL, 1) != TWI_OK)
		bad |= 1u << 0;
	if (dac_command(DAC_GAIN_2, 1) != TWI_OK)
		bad |= 1u << 1;
	if (dac_command(DAC_PD_NORMAL, 2) != TWI_OK)
		bad |= 1u << 2;
	return bad | dac_check(0, 1);
}

/* Writes the vented state to the outputs, then to the EEPROM (Sequential
 * Write from channel A: VREF PD1 PD0 Gx D11..D8, D7..D0 per channel), waits
 * for RDY (the part acknowledges nothing while its EEPROM is busy, 25 ms
 * typical and 50 ms at most), and reads it back. ERR_DAC's detail, or 0. */
static uint16_t dac_persist_safe(void)
{
	static const uint16_t vented[4] = { 0, 0, 0, 0 };
	uint8_t seq[9] = { 0x50 };
	for (uint8_t ch = 0; ch < 4; ch++) {
		seq[1 + 2 * ch] = DAC_UPPER_VENTED;
		seq[2 + 2 * ch] = 0;
	}
	if (dac_write_tried(vented) != TWI_OK)
		return 1u << 3;
	for (uint8_t ch = 0; ch < 4; ch++)
		outputs[ch] = 0;
	if (twi_write(DAC_ADDRESS, seq, sizeof seq) != TWI_OK)
		return 1u << 5;
	/* RDY/BSY is bit 7 of each status byte; poll it for up to 100 ms. */
	uint32_t t0 = clock_ms();
	for (;;) {
		uint8_t st;
		if (twi_read(DAC_ADDRESS, &st, 1) == TWI_OK && (st & 0x80))
			break;
		if (clock_ms() - t0 > 100)
			return 1u << 6;
		wdt_reset(); /* a 50 ms EEPROM write must not look like a stalled loop */
	}
	return dac_check(1, 1);
}

/* The AVR watchdog's interrupt: the main loop has not come round for 120 ms.
 * It may have stopped anywhere, in the middle of an I2C transfer too, so the
 * transfer is abandoned (TWCR = 0), the bus freed, and the outputs put at
 * rest with the TWI's own timeouts. It never returns into what it
 * interrupted: it waits for the reset that the watchdog's next timeout
 * makes, leaving a marker so that the next boot says why. */
ISR(WDT_vect)
{
	twi_abandon();
	twi_recover();
	dac_write_tried(wd_safe);
	wdt_marker = WDT_MARKER;
	for (;;) {
	}
}

/* --- sending ------------------------------------------------------------- */

static void send_ack(uint16_t seq, uint8_t type)
{
	uint8_t p[3];
	put_u16(p, seq);
	p[2] = type;
	uart_send(MSG_ACK, p, sizeof p);
}

static void send_error(uint16_t seq, uint8_t type, uint8_t code, uint16_t detail)
{
	uint8_t p[6];
	put_u16(p, seq);
	p[2] = type;
	p[3] = code;
	put_u16(p + 4, detail);
	uart_send(MSG_ERROR, p, sizeof p);
}

static void send_status(void)
{
	uint8_t p[44];
	uint8_t *q = put_u32(p, clock_us());
	q = put_u16(q, uart_tx_pending());
	q = put_u32(q, overflows);
	q = put_u16(q, i2c_errors);
	q = put_u16(q, (uint16_t)(rx_errors + uart_rx_overruns));
	*q++ = wd_tripped;
	for (uint8_t ch = 0; ch < 4; ch++)
		q = put_u16(q, outputs[ch]);
	for (uint8_t ch = 0; ch < 4; ch++)
		q = put_u16(q, monitors[ch]);
	uint32_t edges;
	cli();
	edges = int0_edges;
	sei();
	q = put_u32(q, edges);
	q = put_u32(q, sample_seq);
	*q++ = INTB_LOW() ? 1 : 0;
	if (register_read_min_ticks != 0)
		register_read_ticks = register_read_min_ticks;
	register_read_min_ticks = 0;
	q = put_u16(q, register_read_ticks);
	put_u16(q, edge_to_last_read_max_us);
	edge_to_last_read_max_us = 0;
	uart_send(MSG_STATUS, p, sizeof p);
}

/* A failed transfer: counted, and for the bridge's own reads (seq 0)
 * reported at most once per status interval so that a dead bus does not
 * flood the link. */
static void i2c_failed(uint16_t seq, uint8_t type, uint16_t detail)
{
	i2c_errors++;
	if (seq != 0 || type != 0) {
		send_error(seq, type, ERR_I2C, detail);
	} else if (clock_ms() - last_i2c_report_ms >= STATUS_INTERVAL_MS) {
		last_i2c_report_ms = clock_ms();
		send_error(0, 0, ERR_I2C, detail);
	}
}

/* Every bus recovery is said once, asynchronously, with their count. */
static void report_recoveries(void)
{
	if (twi_recoveries != reported_recoveries) {
		reported_recoveries = twi_recoveries;
		send_error(0, 0, ERR_I2C_BUS_RECOVERED, twi_recoveries);
	}
}

/* --- streaming ----------------------------------------------------------- */

static void read_set_at_edge(void);
static volatile uint8_t set_reading;

ISR(INT0_vect)
{
	int0_edges++;
	if (!streaming || edge_pending)
		return;
	edge_ticks = TCNT1;
	edge_us = clock_us();
	edge_pending = 1;
	if (!set_reading && twi_idle())
		read_set_at_edge();
}

/* STATUS, then DATA0..3 MSB and LSB, channel 0 first, each MSB's end judged
 * against when that channel's next result can land (docs/bridge-protocol.md,
 * "Streaming", steps 3-5). The nine reads run in the background on the TWI
 * interrupt (read_set_begin), and the main loop sleeps through their bus
 * time; read_set_end judges and sends the sample once they are done. */
static const uint8_t set_regs[9] = {
	LDC_STATUS,        LDC_DATA_MSB(0), LDC_DATA_LSB(0), LDC_DATA_MSB(1), LDC_DATA_LSB(1),
	LDC_DATA_MSB(2),   LDC_DATA_LSB(2), LDC_DATA_MSB(3), LDC_DATA_LSB(3),
};
static uint16_t set_values[9];
/* TCNT1 at the end of each channel's MSB read. */
static uint16_t set_msb_end_ticks[4];
static uint32_t set_edge;
static uint16_t set_edge_ticks;
static uint32_t set_lost;
static uint8_t set_flags;

/* A set's reads started in the INTB interrupt itself, when the TWI is
 * idle: within microseconds of the edge, whatever the main loop is doing
 * (a status frame, a host command). Its edge is fresh: nothing was lost. */
static void read_set_at_edge(void)
{
	set_reading = 1;
	set_edge = edge_us;
	set_edge_ticks = edge_ticks;
	edge_pending = 0;
	last_edge_us = set_edge;
	no_drdy_reported = 0;
	set_flags = 0;
	set_lost = 0;
	twi_async_begin(chip_address, set_regs, set_values, sizeof set_regs, set_msb_end_ticks);
}

/* A set's reads started by the main loop: its edge came while the TWI was
 * busy, or was found by INTB's level. */
static void read_set_begin(void)
{
	uint32_t edge;
	cli();
	edge = edge_us;
	set_edge_ticks = edge_ticks;
	edge_pending = 0;
	set_reading = 1; /* claimed before the interrupt can start another */
	sei();
	last_edge_us = edge;
	no_drdy_reported = 0;
	set_flags = 0;
	uint32_t start = clock_us();
	/* A 32-bit division costs about 40 us here: only when a set was lost. */
	uint32_t held = start - edge;
	set_lost = held >= period_us ? held / period_us : 0;
	if (set_lost >= 1 || edge_unstamped)
		set_flags |= FLAG_MISSED_EDGE;
	edge_unstamped = 0;
	set_edge = edge;
	twi_async_begin(chip_address, set_regs, set_values, sizeof set_regs, set_msb_end_ticks);
}

static void read_set_end(void)
{
	uint8_t r = twi_async_poll();
	if (r == TWI_BUSY)
		return;
	set_reading = 0;
	if (r != TWI_OK) {
		i2c_failed(0, 0, LDC_STATUS);
		return;
	}
	if (register_read_min_ticks == 0 || twi_async_first_ticks < register_read_min_ticks)
		register_read_min_ticks = twi_async_first_ticks;
	uint32_t edge = set_edge;
	uint8_t flags = set_flags;
	/* A set whose edge is a period old or more is flagged already, and its
	 * 16-bit tick sums could have wrapped. */
	for (uint8_t ch = 0; ch < 4 && set_lost == 0; ch++) {
		uint32_t end_ns = (uint32_t)(uint16_t)(set_msb_end_ticks[ch] - set_edge_ticks) * 500UL;
		uint32_t lands_ns = dwell_ns * (uint32_t)(ch + 1);
		if (lands_ns < dwell_ns) /* a dwell over a second: never late */
			lands_ns = 0xFFFFFFFFUL;
		if (end_ns > lands_ns)
			flags |= FLAG_LATE_READ;
	}
	uint32_t took = clock_us() - edge;
	uint16_t took16 = took > 0xFFFF ? 0xFFFF : (uint16_t)took;
	if (took16 > edge_to_last_read_max_us)
		edge_to_last_read_max_us = took16;
	if (flags) {
		uint32_t missed = set_lost >= 1 ? set_lost : 1;
		overflows += missed;
		if (set_lost >= 1)
			send_error(0, 0, ERR_OVERFLOW, missed > 0xFFFF ? 0xFFFF : (uint16_t)missed);
	}
	uint8_t p[27];
	uint8_t *q = put_u32(p, sample_seq++);
	q = put_u32(q, edge);
	q = put_u16(q, set_values[0]);
	for (uint8_t ch = 0; ch < 4; ch++)
		q = put_u32(q, (uint32_t)set_values[1 + 2 * ch] << 16 | set_values[2 + 2 * ch]);
	*q = flags;
	uart_send(MSG_SAMPLE, p, sizeof p);
}

/* Streaming starts at the next falling edge of INTB. STATUS is read only
 * after INTB (DS-A §8.1.8): a data-ready from before the start (INTB already
 * low) is of unknown age, so STATUS is read to release it, and the set is
 * dropped rather than sent with a guessed time; with INTB high there is
 * nothing to read until the edge. If INTB is low again after the read, a set
 * landed meanwhile, and it is released the same way. */
static uint8_t start_stream(void)
{
	uint16_t status;
	uint8_t r = TWI_OK;
	for (uint8_t tries = 0; tries < 3; tries++) {
		cli();
		EIFR = _BV(INTF0);
		edge_pending = 0;
		streaming = 1;
		uint8_t low = INTB_LOW();
		sei();
		if (!low)
			break;
		r = twi_read_reg16(chip_address, LDC_STATUS, &status);
		if (r != TWI_OK)
			break;
	}
	last_edge_us = clock_us();
	no_drdy_reported = 0;
	next_status_ms = clock_ms();
	return r;
}

/* --- commands ------------------------------------------------------------ */

static void handle(const struct frame *f)
{
	const uint8_t *p = f->payload;
	static const uint8_t want_len[] = {
#ifdef BRIDGE_TEST_HOOKS
		[0x7E] = 0, [0x7F] = 0,
#endif
		[MSG_IDENTIFY] = 0,        [MSG_WRITE_REGISTER] = 3, [MSG_READ_REGISTER] = 1,
		[MSG_START_STREAM] = 8,    [MSG_STOP_STREAM] = 0,    [MSG_SET_OUTPUTS] = 8,
		[MSG_HEARTBEAT] = 0,       [MSG_CONFIGURE_WATCHDOG] = 10,
		[MSG_GET_STATUS] = 0,      [MSG_SELECT_CHIP] = 1,
		[MSG_READ_DAC] = 0,        [MSG_PERSIST_DAC_SAFE] = 0,
		[MSG_SCAN_BUS] = 0,
	};
	wd_last_heard_ms = clock_ms(); /* any valid frame feeds the watchdog */
	if (f->type == 0 || f->type >= sizeof want_len) {
		send_error(f->seq, f->type, ERR_UNKNOWN_TYPE, 0);
		return;
	}
	if (f->len != want_len[f->type]) {
		send_error(f->seq, f->type, ERR_BAD_LENGTH, f->len);
		return;
	}
	switch (f->type) {
	case MSG_IDENTIFY: {
		uint8_t r[13];
		r[0] = PROTOCOL_VERSION;
		r[1] = FIRMWARE_MAJOR;
		r[2] = FIRMWARE_MINOR;
		r[3] = FIRMWARE_PATCH;
		put_u32(r + 4, CAP_LDC1614 | CAP_REGULATORS | CAP_OUTPUT_WATCHDOG);
		put_u32(r + 8, 1000000UL);
		r[12] = 4;
		uart_send(MSG_IDENTIFY_REPLY, r, sizeof r);
		break;
	}
	case MSG_WRITE_REGISTER:
		if (twi_write_reg16(chip_address, p[0], get_u16(p + 1)) == TWI_OK)
			send_ack(f->seq, f->type);
		else
			i2c_failed(f->seq, f->type, p[0]);
		break;
	case MSG_READ_REGISTER: {
		uint16_t v;
		if (twi_read_reg16(chip_address, p[0], &v) == TWI_OK) {
			uint8_t r[3];
			r[0] = p[0];
			put_u16(r + 1, v);
			uart_send(MSG_REGISTER_VALUE, r, sizeof r);
		} else {
			i2c_failed(f->seq, f->type, p[0]);
		}
		break;
	}
	case MSG_START_STREAM: {
		uint32_t period = get_u32(p), dwell = get_u32(p + 4);
		if (period < 100 || dwell == 0) {
			send_error(f->seq, f->type, ERR_BAD_ARGUMENT, 0);
			break;
		}
		period_us = period;
		dwell_ns = dwell;
		/* More than NO_DATA_READY_PERIODS whole periods: the division's floor. */
		no_drdy_after_us = (NO_DATA_READY_PERIODS + 1) * period - 1;
		if (start_stream() == TWI_OK)
			send_ack(f->seq, f->type);
		else
			i2c_failed(f->seq, f->type, LDC_STATUS);
		break;
	}
	case MSG_STOP_STREAM:
		streaming = 0;
		edge_pending = 0;
		send_ack(f->seq, f->type);
		break;
	case MSG_SET_OUTPUTS: {
		uint16_t c[4];
		for (uint8_t ch = 0; ch < 4; ch++)
			c[ch] = get_u16(p + 2 * ch);
		if (dac_write(c) == TWI_OK) {
			for (uint8_t ch = 0; ch < 4; ch++)
				outputs[ch] = c[ch];
			wd_tripped = 0;
			send_ack(f->seq, f->type);
		} else {
			/* The DAC has no registers: its detail is 0x100 + its address. */
			i2c_failed(f->seq, f->type, 0x100 | DAC_ADDRESS);
		}
		break;
	}
	case MSG_HEARTBEAT:
		send_ack(f->seq, f->type);
		break;
	case MSG_CONFIGURE_WATCHDOG: {
		uint16_t t = get_u16(p);
		if (t < 10) {
			send_error(f->seq, f->type, ERR_BAD_ARGUMENT, t);
			break;
		}
		wd_timeout_ms = t;
		for (uint8_t ch = 0; ch < 4; ch++)
			wd_safe[ch] = get_u16(p + 2 + 2 * ch);
		send_ack(f->seq, f->type);
		break;
	}
	case MSG_GET_STATUS:
		send_status();
		break;
	case MSG_SELECT_CHIP:
		if (streaming || (p[0] != LDC_ADDRESS_LOW && p[0] != LDC_ADDRESS_HIGH)) {
			send_error(f->seq, f->type, ERR_BAD_ARGUMENT, p[0]);
		} else {
			chip_address = p[0];
			send_ack(f->seq, f->type);
		}
		break;
	case MSG_SCAN_BUS:
		if (streaming) {
			send_error(f->seq, f->type, ERR_BAD_ARGUMENT, 0);
		} else {
			uint8_t r[2];
			r[0] = (uint8_t)(twi_probe(LDC_ADDRESS_LOW) | twi_probe(LDC_ADDRESS_HIGH) << 1 | twi_probe(DAC_ADDRESS) << 2);
			r[1] = DAC_ADDRESS;
			uart_send(MSG_BUS_SCAN, r, sizeof r);
		}
		break;
	case MSG_READ_DAC:
		if (twi_read(DAC_ADDRESS, dac_state, sizeof dac_state) == TWI_OK)
			uart_send(MSG_DAC_STATE, dac_state, sizeof dac_state);
		else
			i2c_failed(f->seq, f->type, 0x100 | DAC_ADDRESS);
		break;
	case MSG_PERSIST_DAC_SAFE: {
		uint16_t bad = dac_persist_safe();
		if (bad)
			send_error(f->seq, f->type, ERR_DAC, bad);
		else
			send_ack(f->seq, f->type);
		break;
	}
#ifdef BRIDGE_TEST_HOOKS
	/* Built only for the in-the-loop tests (make EXTRA_CFLAGS=-DBRIDGE_TEST_HOOKS):
	 * 0x7F stalls the main loop, so that the AVR watchdog must reset the MCU. */
	case 0x7F:
		send_ack(f->seq, f->type);
		for (;;) {
		}
	/* 0x7E stalls it in the middle of an I2C transfer to the DAC: START,
	 * its address and one byte, and no STOP. */
	case 0x7E:
		send_ack(f->seq, f->type);
		twi_test_begin(DAC_ADDRESS, 0x0F);
		for (;;) {
		}
#endif
	default: /* a gap in the table: not a host message */
		send_error(f->seq, f->type, ERR_UNKNOWN_TYPE, 0);
		break;
	}
}

/* Takes received bytes up to and including the next complete frame, and
 * handles it. Returns 1 when a frame ended (another may follow), 0 when the
 * ring ran dry. One frame at a time, so that the main loop can read a pending
 * set between commands: a burst of host frames must not hold up a set. */
static uint8_t receive(void)
{
	int16_t c;
	while ((c = uart_getc()) >= 0) {
		if (c != 0) {
			if (rx_len < RX_FRAME_MAX)
				rx_buf[rx_len++] = (uint8_t)c;
			else
				rx_overlong = 1;
			continue;
		}
		if (rx_overlong) {
			rx_errors++;
		} else if (rx_len > 0) {
			uint8_t body[RX_FRAME_MAX];
			struct frame f;
			if (frame_decode(rx_buf, rx_len, body, &f) == 0)
				handle(&f);
			else
				rx_errors++;
		}
		rx_len = 0;
		rx_overlong = 0;
		return 1;
	}
	return 0;
}

/* --- timers -------------------------------------------------------------- */

static void adc_start(void)
{
	ADMUX = (uint8_t)(_BV(REFS0) | adc_channel); /* AVcc reference */
	ADCSRA = _BV(ADEN) | _BV(ADSC) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0);
}

/* Takes the finished conversion and starts the next channel's. */
static void adc_poll(void)
{
	if (ADCSRA & _BV(ADSC))
		return;
	monitors[adc_channel] = (uint16_t)(ADC << 6);
	adc_channel = (uint8_t)((adc_channel + 1) & 3);
	adc_start();
}

static void watchdog_trip(void)
{
	wd_due = 0;
	wd_tripped = 1;
	/* Status reports what the DAC was told: the old counts if this failed. */
	if (dac_write_tried(wd_safe) == TWI_OK) {
		for (uint8_t ch = 0; ch < 4; ch++)
			outputs[ch] = wd_safe[ch];
	} else {
		i2c_failed(0, 0, 0x100 | DAC_ADDRESS);
	}
	send_error(0, 0, ERR_WATCHDOG, 0);
}

static void timers(void)
{
	uint32_t now_ms = clock_ms();
	adc_poll();
	/* The output watchdog: silence from the host puts the outputs safe. A
	 * set's background reads hold the bus, and sets follow each other
	 * closely, so a timeout found during them trips the moment they end
	 * (bridge_poll), not at a later tick that happens to fall between sets. */
	if (!wd_tripped && now_ms - wd_last_heard_ms > wd_timeout_ms) {
		if (set_reading)
			wd_due = 1;
		else
			watchdog_trip();
	}
	if (!streaming)
		return;
	/* The clock and the last edge together, with interrupts off: the INTB
	 * interrupt may take an edge (and start its reads, STATUS, which
	 * releases INTB, not yet read) between two separate reads of them, and
	 * an edge later than `now` would read as a silence of 71 minutes. */
	cli();
	uint32_t now_us = clock_us();
	uint32_t since_edge_us = now_us - last_edge_us;
	uint8_t pending = edge_pending;
	/* INTB low with no edge taken: an edge was lost (or INTB was low when
	 * streaming began). Read it as an edge now; its lateness is judged as
	 * any other's. */
	if (!pending && !set_reading && INTB_LOW() && since_edge_us > period_us) {
		edge_ticks = TCNT1;
		edge_us = now_us;
		edge_pending = 1;
		edge_unstamped = 1;
		pending = 1;
	}
	sei();
	/* No edge for NO_DATA_READY_PERIODS set periods: INTB unwired, the chip
	 * asleep, reset or unpowered. Said once until an edge comes. */
	if (!pending && !set_reading && !no_drdy_reported && since_edge_us > no_drdy_after_us) {
		uint32_t waited = since_edge_us / period_us;
		no_drdy_reported = 1;
		send_error(0, 0, ERR_NO_DATA_READY, waited > 0xFFFF ? 0xFFFF : (uint16_t)waited);
	}
	if ((int32_t)(now_ms - next_status_ms) >= 0) {
		next_status_ms = now_ms + STATUS_INTERVAL_MS;
		send_status();
	}
}

/* --- entry points -------------------------------------------------------- */

void bridge_init(void)
{
	clock_init();
	twi_init();
	sei();
	/* After any reset the regulators start vented: the DAC may hold what it
	 * was last told, or its EEPROM's power-up values, at a reference the
	 * firmware did not choose. */
	uint16_t dac_bad = dac_setup();
	uart_init();
	send_boot();
	if (dac_bad)
		send_error(0, 0, ERR_DAC, dac_bad);
	/* INTB: open drain, pulled up; INT0 on the falling edge. */
	DDRD &= (uint8_t)~_BV(PD2);
	PORTD |= _BV(PD2);
	EICRA = _BV(ISC01);
	EIFR = _BV(INTF0);
	EIMSK = _BV(INT0);
	/* The monitor inputs: digital input buffers off on ADC0..3. */
	DIDR0 = _BV(ADC0D) | _BV(ADC1D) | _BV(ADC2D) | _BV(ADC3D);
	adc_start();
	wd_last_heard_ms = clock_ms();
}

void bridge_poll(void)
{
	/* During a set's background reads only the millisecond timers run. */
	if (set_reading && twi_async_running()) {
		if (clock_ms_ticked) {
			clock_ms_ticked = 0;
			timers();
		}
		return;
	}
	/* A set's reads first; host frames between sets only, since a command
	 * may need the bus (the RX ring holds 1.3 ms of host bytes at 1 Mbaud). */
	do {
		if (set_reading)
			read_set_end();
		if (!set_reading && wd_due && !wd_tripped)
			watchdog_trip();
		if (!set_reading && streaming && edge_pending)
			read_set_begin();
	} while (!set_reading && uart_rx_available() && receive());
	/* The timers once a millisecond: the loop also wakes for every byte the
	 * UART sends and every step of a set's reads, and the timers' work
	 * would cost more than a byte takes to send. */
	if (clock_ms_ticked) {
		clock_ms_ticked = 0;
		timers();
		report_recoveries();
	}
}

uint8_t bridge_busy(void)
{
	if (clock_ms_ticked)
		return 1;
	if (set_reading)
		return !twi_async_running(); /* the reads are done: collect them */
	return (streaming && edge_pending) || uart_rx_available();
}
