/*
 * bellows firmware harness: runs the bridge firmware's ELF, the very file
 * that `make flash` writes to a board, in simavr, in wall-clock time.
 *
 *   harness --elf build/bridge.elf --socket PATH [--board uno|nano-old|bare] [--boot-ms MS]
 *           [--twi real|simavr] [--twi-rise-ns NS]
 *
 * - The UART is a pseudo-terminal. The host (bellowsd) opens its slave like
 *   any serial port; bytes cross at the UART's own pace.
 * - The TWI bus goes to the chip and plant models in bellows-mock (Rust,
 *   device/src/mock/firmware.rs) over the Unix socket PATH, one transaction
 *   step at a time, stamped with simavr's time. This harness holds no model
 *   of the LDC1614 or the MCP4728: which addresses answer comes from the
 *   model, every pointer byte and every read goes to the model synchronously,
 *   and every written byte reaches it before the next read.
 * - INTB (PD2) is driven from the model: each reply says the pin's level and
 *   when the next data-ready edge is due, and a cycle timer wakes the model
 *   then.
 * - simavr does not run at wall-clock rate by itself: this loop compares
 *   avr->cycle with CLOCK_MONOTONIC and sleeps when the AVR is ahead, so the
 *   bridge's microsecond clock runs at the host's rate.
 * - Bus faults the model asks for are played here, where the pins are: a
 *   silent bus NACKs every address; a stuck one also holds SDA (PC4) low
 *   until nine falling edges on SCL (PC5) are counted, as a slave interrupted
 *   mid-byte lets go after the master clocks it out.
 *
 * - The board around the MCU (--board): an Uno's or Nano's DTR line resets
 *   the MCU when the host opens the port, if HUPCL was set when it was last
 *   closed (read through the pty's master, which shares the slave's termios);
 *   every reset costs the fuses' 65 ms start-up delay, and a bootloader's
 *   time passes before the ELF runs. `uno` is Optiboot 4.4 as Arduino ships
 *   it: only an external reset runs it (--boot-ms, then its own watchdog
 *   reset), it clears MCUSR and hands nothing over in r2. `nano-old` is
 *   ATmegaBOOT: it runs after every reset, leaves MCUSR alone, and after a
 *   watchdog reset never reaches the ELF (the watchdog keeps running at its
 *   shortest period), until a power cycle. `bare` is no board: the ELF runs
 *   at once and opens reset nothing. Bytes that reach the MCU while a
 *   bootloader runs are counted, not delivered.
 *
 * - I2C at its real timing (--twi real, the default): simavr 1.6 counts 9 us
 *   a byte whatever TWBR says and nothing for START, repeated START and
 *   STOP, and its step timer cannot be slowed from outside. The harness
 *   wraps simavr's TWCR write handler: after it, the step timer it set is
 *   found in the cycle-timer pool and moved to when the step really ends: a
 *   byte is 9 SCL periods of (16 + 2 TWBR 4^TWPS) / F_CPU plus 9 rise times;
 *   START, Sr and STOP one SCL period each, as the TWI's bit-rate generator
 *   times them, and never less than their fast-mode minimums (t_HD;STA,
 *   t_SU;STA + t_HD;STA, t_SU;STO); t_BUF (1.3 us) before the next START. A
 *   register read is then 48 bit times on the bus. The interrupt moves with it,
 *   and writing TWINT = 1 clears the flag and its pending interrupt, as on
 *   the part, so that an interrupt-driven firmware sees no storm.
 *
 * The socket protocol (little-endian) is documented in docs/firmware.md and
 * implemented on the other side by device/src/mock/firmware.rs.
 *
 * This program links libsimavr, which is GPL-3; see LICENSE-NOTE beside it.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_adc.h>
#include <avr_ioport.h>
#include <avr_twi.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_irq.h>

/* Requests, harness -> model. */
enum {
	OP_HELLO = 1,   /* data: the pty slave's path; reply data: present addresses */
	OP_POINTER = 2, /* first byte written after SLA+W; reply status: ACK or NACK */
	OP_DATA = 3,    /* the bytes written after it (maybe none), at STOP or Sr; no reply */
	OP_READ = 4,    /* data: bytes of this read had so far, u8; reply data: the next two */
	OP_TICK = 5,    /* time only; reply: the INTB level, the next edge, and data:
	                 * the four monitor voltages at ADC0..3, mV, u16 each */
	OP_EVENT = 6,   /* data: kind u8, value u32; no reply */
	OP_PTY = 7,     /* data: a new pty slave's path; no reply */
	OP_RX = 8,      /* data: count u32 of host bytes fed to the UART now; no reply */
};

/* Events. */
enum {
	EV_SCL_FALLS = 1,   /* value: falling SCL edges while the stuck fault held SDA */
	EV_STACK_USED = 2,  /* value: the stack's high-water mark, bytes */
	EV_IDLE_PERMILLE = 3, /* value: idle cycles per thousand since the last report */
	EV_SETS = 4,        /* value: sample frames the firmware sent since the start */
	EV_LATENCY_MAX_NS = 5, /* value: INTB edge to the last sample byte on the wire, the most since the last report, ns */
	EV_LATENCY_SUM = 6, /* value: the sum of those latencies since the last report, us */
	EV_LATENCY_N = 7,   /* value: how many */
	EV_IDLE_CYCLES_PER_SET = 8, /* value: idle cycles per sample frame since the last report */
	EV_RESET = 9,       /* value: the MCU was reset; its cause (RC_*) */
	EV_OPEN = 10,       /* value: the host opened the port (opens so far) */
	EV_BOOT_LOOPS = 11, /* value: boot-loop resets so far (nano-old after a watchdog reset) */
	EV_BOOTLOADER_RX = 12, /* value: bytes that reached the MCU while a bootloader ran, so far */
	EV_REGISTER_READ_NS = 13, /* value: the last register read's bus time (its steps' own durations), ns */
	EV_REGISTER_READ_ELAPSED_NS = 14, /* value: the same read, START to the end of STOP with the master's gaps, ns */
};

/* Reset causes in EV_RESET, as the boot frame numbers them. */
enum { RC_POWER_ON = 1, RC_EXTERNAL = 2, RC_BROWN_OUT = 3, RC_WATCHDOG = 4 };

/* Faults the model asks for (reply byte 2). */
enum { FAULT_NONE = 0, FAULT_SILENT = 1, FAULT_STUCK = 2 };

/* Commands the model sends in a reply (byte 4), with an argument (bytes 5..7). */
enum {
	CMD_NONE = 0,
	CMD_REOPEN_PTY = 1,  /* arg: ms until the new pty */
	CMD_RESET_BRIDGE = 2, /* a brown-out reset of the MCU */
	CMD_POWER_CYCLE = 3, /* power off and on: RAM lost, PORF */
};

/* The ATmega328P's TWCR in data space, and its TWINT bit. */
#define TWCR_ADDR 0xBC
#define TWINT_BIT 0x80
/* MCUSR and WDTCSR in data space, and their bits. */
#define MCUSR_ADDR 0x54
#define WDTCSR_ADDR 0x60
#define PORF 0x01
#define EXTRF 0x02
#define BORF 0x04
#define WDRF 0x08
#define WDCE 0x10
#define WDE 0x08

enum board { BOARD_BARE, BOARD_UNO, BOARD_NANO_OLD };
static enum board board = BOARD_BARE;
/* The bootloader's own time: Optiboot 4.4's LED flashes and its 1 s wait. */
static uint32_t boot_ms = 1375;
/* SUT/CKSEL of the Arduino fuses: 16K CK + 65 ms after every reset. */
#define RESET_DELAY_MS 65
/* ATmegaBOOT's boot loop: the reset delay plus the 15 ms watchdog. */
#define BOOT_LOOP_MS (RESET_DELAY_MS + 15)

#define REQ_HEADER 16
#define REPLY_HEADER 16
#define NO_EDGE UINT64_MAX

static avr_t *avr;
/* HARNESS_TRACE=1 prints every TWI step and status with its simavr time, µs. */
static int trace;
static int sock = -1;
static uint64_t freq;

/* --- time ---------------------------------------------------------------- */

static uint64_t sim_ns(void)
{
	uint64_t c = avr->cycle;
	return c / freq * 1000000000ULL + c % freq * 1000000000ULL / freq;
}

static uint64_t wall_ns(void)
{
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return (uint64_t)ts.tv_sec * 1000000000ULL + (uint64_t)ts.tv_nsec;
}

static avr_cycle_count_t ns_to_cycles(uint64_t ns)
{
	return ns / 1000000000ULL * freq + ns % 1000000000ULL * freq / 1000000000ULL;
}

/* --- the socket ---------------------------------------------------------- */

static void die(const char *what)
{
	fprintf(stderr, "harness: %s: %s\n", what, strerror(errno));
	exit(2);
}

static void write_all(const uint8_t *b, size_t n)
{
	while (n > 0) {
		ssize_t w = write(sock, b, n);
		if (w < 0 && errno == EINTR)
			continue;
		if (w <= 0) {
			/* The model went away: bellows-mock stopped. Nothing to run for. */
			exit(0);
		}
		b += w;
		n -= (size_t)w;
	}
}

static void read_all(uint8_t *b, size_t n)
{
	while (n > 0) {
		ssize_t r = read(sock, b, n);
		if (r < 0 && errno == EINTR)
			continue;
		if (r <= 0)
			exit(0);
		b += r;
		n -= (size_t)r;
	}
}

static void put64(uint8_t *p, uint64_t v)
{
	for (int i = 0; i < 8; i++)
		p[i] = (uint8_t)(v >> (8 * i));
}

static uint64_t get64(const uint8_t *p)
{
	uint64_t v = 0;
	for (int i = 7; i >= 0; i--)
		v = v << 8 | p[i];
	return v;
}

static void send_req(uint8_t op, uint8_t addr, const uint8_t *data, uint8_t len)
{
	uint8_t b[REQ_HEADER + 255];
	memset(b, 0, REQ_HEADER);
	b[0] = op;
	b[1] = addr;
	b[2] = len;
	put64(b + 8, sim_ns());
	if (len)
		memcpy(b + REQ_HEADER, data, len);
	write_all(b, REQ_HEADER + (size_t)len);
}

static void send_event(uint8_t kind, uint32_t value)
{
	uint8_t d[5] = { kind, (uint8_t)value, (uint8_t)(value >> 8), (uint8_t)(value >> 16), (uint8_t)(value >> 24) };
	send_req(OP_EVENT, 0, d, sizeof d);
}

struct reply {
	uint8_t status; /* 0 ACK, 1 NACK */
	uint8_t intb;   /* 1 high (released), 0 low (asserted) */
	uint8_t fault;
	uint8_t len;
	uint8_t cmd;
	uint32_t cmd_arg;
	uint64_t next_edge_ns;
	uint8_t data[255];
};

static void apply_reply(const struct reply *r);
static void board_reset(uint8_t cause);

static void transact(uint8_t op, uint8_t addr, const uint8_t *data, uint8_t len, struct reply *r)
{
	send_req(op, addr, data, len);
	uint8_t h[REPLY_HEADER];
	read_all(h, sizeof h);
	r->status = h[0];
	r->intb = h[1];
	r->fault = h[2];
	r->len = h[3];
	r->cmd = h[4];
	r->cmd_arg = (uint32_t)h[5] | (uint32_t)h[6] << 8 | (uint32_t)h[7] << 16;
	r->next_edge_ns = get64(h + 8);
	if (r->len)
		read_all(r->data, r->len);
	apply_reply(r);
}

/* --- pins ---------------------------------------------------------------- */

static avr_irq_t *intb_pin, *sda_pin, *scl_pin;
static uint8_t intb_level = 1;
static uint64_t intb_fell_ns;
static uint8_t fault;
static uint8_t sda_held;
static uint32_t scl_falls;
static uint8_t scl_level = 1;

static void set_intb(uint8_t level)
{
	if (level == intb_level)
		return;
	if (!level)
		intb_fell_ns = sim_ns();
	if (trace)
		fprintf(stderr, "%llu intb %d\n", (unsigned long long)sim_ns() / 1000, level);
	intb_level = level;
	avr_raise_irq(intb_pin, level);
}

static void scl_changed(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	(void)param;
	uint8_t level = value ? 1 : 0;
	if (scl_level && !level && sda_held) {
		scl_falls++;
		if (scl_falls >= 9) {
			/* The stuck slave has clocked out its byte and lets SDA go. */
			sda_held = 0;
			avr_raise_irq(sda_pin, 1);
			send_event(EV_SCL_FALLS, scl_falls);
		}
	}
	scl_level = level;
}

/* --- INTB: wake the model when its next edge is due ---------------------- */

static avr_irq_t *adc_pins[4];

/* A TICK's reply carries the regulators' monitor voltages. */
static void tick(void)
{
	struct reply r;
	transact(OP_TICK, 0, NULL, 0, &r);
	if (r.len == 8)
		for (int ch = 0; ch < 4; ch++)
			avr_raise_irq(adc_pins[ch], (uint32_t)r.data[2 * ch] | (uint32_t)r.data[2 * ch + 1] << 8);
}

static avr_cycle_count_t edge_due(struct avr_t *a, avr_cycle_count_t when, void *param)
{
	(void)a;
	(void)when;
	(void)param;
	tick();
	return 0;
}

static int pty_master = -1;
static uint64_t reopen_at_ns;
/* A reset the model asked for, done by the main loop: a reply can arrive
 * inside one of simavr's cycle-timer callbacks (an INTB edge's, a TWI
 * step's), and avr_reset() there rebuilds the very timer list simavr is
 * walking, which loses timers (the firmware's clock and watchdog among
 * them) and leaves the MCU asleep for good. -1: none. */
static int reset_pending = -1;

static void apply_reply(const struct reply *r)
{
	set_intb(r->intb);
	avr_cycle_timer_cancel(avr, edge_due, NULL);
	if (r->next_edge_ns != NO_EDGE) {
		uint64_t now = sim_ns();
		uint64_t at = r->next_edge_ns > now ? r->next_edge_ns - now : 0;
		avr_cycle_timer_register(avr, ns_to_cycles(at) + 1, edge_due, NULL);
	}
	if (r->fault != fault) {
		fault = r->fault;
		if (fault == FAULT_STUCK) {
			sda_held = 1;
			scl_falls = 0;
			avr_raise_irq(sda_pin, 0);
		}
	}
	if (r->cmd == CMD_REOPEN_PTY && pty_master >= 0) {
		close(pty_master);
		pty_master = -1;
		reopen_at_ns = wall_ns() + (uint64_t)r->cmd_arg * 1000000ULL;
	}
	if (r->cmd == CMD_RESET_BRIDGE)
		reset_pending = RC_BROWN_OUT;
	if (r->cmd == CMD_POWER_CYCLE)
		reset_pending = RC_POWER_ON;
}

/* --- I2C at its real timing ---------------------------------------------- */

#define TWBR_ADDR 0xB8
#define TWSR_ADDR 0xB9
#define TWEN_BIT 0x04
#define TWSTO_BIT 0x10
#define TWSTA_BIT 0x20
/* Fast-mode minimums (UM10204 Table 10), ns. */
#define T_HD_STA_NS 600
#define T_SU_STA_NS 600
#define T_SU_STO_NS 600
#define T_BUF_NS 1300

static int twi_real = 1;
static uint32_t twi_rise_ns = 300;
static avr_twi_t *twi_dev;
static avr_io_write_t twcr_orig;
static void *twcr_orig_param;
static uint64_t bus_free_at_ns;
static uint8_t in_transfer;
/* The transfer under way, for the register-read time. */
static uint64_t txn_start_ns, txn_bus_ns;
static uint8_t txn_restarts, txn_reads;

/* One SCL period through the rise time, ns. */
static uint64_t scl_period_ns(void)
{
	uint32_t twbr = avr->data[TWBR_ADDR];
	uint32_t twps = avr->data[TWSR_ADDR] & 3;
	uint64_t cycles = 16 + 2ULL * twbr * (1u << (2 * twps));
	return cycles * 1000000000ULL / freq + twi_rise_ns;
}

/* A START, Sr or STOP: one SCL period, never less than its fast-mode minimum. */
static uint64_t condition_ns(uint64_t minimum_ns)
{
	uint64_t p = scl_period_ns();
	return p > minimum_ns ? p : minimum_ns;
}

static avr_cycle_count_t stop_done(struct avr_t *a, avr_cycle_count_t when, void *param)
{
	(void)when;
	(void)param;
	a->data[TWCR_ADDR] &= (uint8_t)~TWSTO_BIT;
	return 0;
}

/* The TWI's own step timer, if one is pending. */
static avr_cycle_timer_slot_p twi_timer(void)
{
	for (avr_cycle_timer_slot_p t = avr->cycle_timers.timer; t; t = t->next)
		if (t->param == twi_dev)
			return t;
	return NULL;
}

static void twcr_write(struct avr_t *a, avr_io_addr_t addr, uint8_t v, void *param)
{
	(void)param;
	twcr_orig(a, addr, v, twcr_orig_param);
	if (!(v & TWEN_BIT)) {
		in_transfer = 0;
		return;
	}
	uint64_t now = sim_ns();
	if (v & TWSTO_BIT) {
		if (twi_real) {
			/* simavr did the STOP at once: TWSTO reads set until it is on
			 * the bus, and the bus is free t_BUF after. */
			uint64_t stop = condition_ns(T_SU_STO_NS);
			a->data[TWCR_ADDR] |= TWSTO_BIT;
			avr_cycle_timer_register(a, ns_to_cycles(stop) + 1, stop_done, NULL);
			bus_free_at_ns = now + stop + T_BUF_NS;
			if (in_transfer && txn_restarts == 1 && txn_reads == 2) {
				send_event(EV_REGISTER_READ_NS, (uint32_t)(txn_bus_ns + stop));
				send_event(EV_REGISTER_READ_ELAPSED_NS, (uint32_t)(now + stop - txn_start_ns));
			}
		}
		in_transfer = 0;
		return;
	}
	if (!(v & TWINT_BIT))
		return;
	avr_cycle_timer_slot_p t = twi_timer();
	if (!t)
		return;
	uint64_t d;
	if (v & TWSTA_BIT) {
		if (in_transfer) {
			d = condition_ns(T_SU_STA_NS + T_HD_STA_NS);
			txn_restarts++;
			txn_bus_ns += d;
		} else {
			uint64_t wait = bus_free_at_ns > now ? bus_free_at_ns - now : 0;
			d = condition_ns(T_HD_STA_NS);
			in_transfer = 1;
			txn_start_ns = now + wait;
			txn_bus_ns = d;
			txn_restarts = 0;
			txn_reads = 0;
			d += wait;
		}
	} else {
		d = 9 * scl_period_ns();
		txn_bus_ns += d;
	}
	/* The step has begun: TWINT is clear, and so is its interrupt, until the
	 * step ends. simavr 1.6 keeps TWINT raised ("sticky") and would leave
	 * the previous step's flag for a polling firmware to read. */
	avr_clear_interrupt(a, &twi_dev->twi);
	a->data[TWCR_ADDR] &= (uint8_t)~TWINT_BIT;
	if (twi_real) {
		avr_cycle_timer_t fn = t->timer;
		avr_cycle_timer_cancel(a, fn, twi_dev);
		avr_cycle_timer_register(a, ns_to_cycles(d) + 1, fn, twi_dev);
	}
}

/* --- I2C ----------------------------------------------------------------- */

static avr_irq_t *twi_in;
static uint8_t present[128];
static uint8_t cur_addr;
static uint8_t selected; /* the current transaction's slave acknowledged its address */
static uint8_t byte_index;
static uint8_t wbuf[64];
static uint8_t wlen;
static uint8_t rbuf[2];
static uint8_t rlen, rpos;
/* Bytes given to the AVR in this read transaction (the DAC reads 24). */
static uint8_t read_total;
/* The write under way has had its first byte (the model has seen it). */
static uint8_t wrote_first;

/* A write ends at STOP or Sr: its bytes after the first go to the model,
 * none too (a one-byte command, such as the DAC's Write VREF). */
static void flush_write(void)
{
	if (wrote_first)
		send_req(OP_DATA, cur_addr, wbuf, wlen);
	wlen = 0;
	wrote_first = 0;
}

static void twi_status(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	(void)param;
	if (trace)
		fprintf(stderr, "%llu status %02x\n", (unsigned long long)sim_ns() / 1000, value);
}

static void twi_msg(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	(void)param;
	avr_twi_msg_irq_t m;
	m.u.v = value;
	uint8_t msg = m.u.twi.msg;
	if (trace)
		fprintf(stderr, "%llu twi %02x addr %02x data %02x intb %d twcr %02x\n", (unsigned long long)sim_ns() / 1000, msg, m.u.twi.addr, m.u.twi.data, intb_level, avr->data[0xBC]);
	/* simavr 1.6 marks TWINT "raise_sticky", so the firmware's write of 1
	 * to TWINT does not clear it, and a firmware that polls TWINT at once
	 * reads the previous step's status. On the part, writing 1 clears it;
	 * do that here, at the step's start, and let simavr's timer set it when
	 * the step ends (docs/firmware.md, "simavr 1.6"). START has no message,
	 * but its status lands with no delay, before the next instruction. */
	if (msg & (TWI_COND_START | TWI_COND_WRITE | TWI_COND_READ))
		avr->data[TWCR_ADDR] &= (uint8_t)~TWINT_BIT;
	if (msg & TWI_COND_STOP) {
		flush_write();
		selected = 0;
	}
	if (msg & TWI_COND_START) {
		flush_write(); /* a repeated START ends the write before it */
		cur_addr = m.u.twi.addr >> 1;
		byte_index = 0;
		rlen = rpos = 0;
		read_total = 0;
		selected = present[cur_addr] && fault == FAULT_NONE;
		if (selected)
			avr_raise_irq(twi_in, avr_twi_irq_msg(TWI_COND_ACK, m.u.twi.addr, 1));
		return;
	}
	if (!selected)
		return; /* silence: simavr reads it as a NACK */
	if (msg & TWI_COND_WRITE) {
		uint8_t ack = 1;
		if (byte_index == 0) {
			struct reply r;
			uint8_t b = m.u.twi.data;
			transact(OP_POINTER, cur_addr, &b, 1, &r);
			ack = r.status == 0;
			wrote_first = ack;
		} else if (wlen < sizeof wbuf) {
			wbuf[wlen++] = m.u.twi.data;
		}
		byte_index++;
		if (ack)
			avr_raise_irq(twi_in, avr_twi_irq_msg(TWI_COND_ACK, m.u.twi.addr, 1));
	}
	if (msg & TWI_COND_READ) {
		txn_reads++;
		if (rpos >= rlen) {
			struct reply r;
			transact(OP_READ, cur_addr, &read_total, 1, &r);
			rlen = r.len > 2 ? 2 : r.len;
			memcpy(rbuf, r.data, rlen);
			rpos = 0;
		}
		uint8_t b = rpos < rlen ? rbuf[rpos++] : 0xFF;
		if (read_total < 255)
			read_total++;
		avr_raise_irq(twi_in, avr_twi_irq_msg(TWI_COND_READ, m.u.twi.addr, b));
	}
}

/* --- the UART and its pty ------------------------------------------------ */

static avr_irq_t *uart_in;
static uint8_t uart_xon = 1;
static uint8_t host_present;
/* Whether HUPCL was set when the host last closed the port (a fresh tty: set). */
static uint8_t hupcl_at_close = 1;
static uint32_t opens;
/* Bytes that arrived while a bootloader ran (not delivered to the ELF). */
static uint32_t bootloader_rx_bytes;
/* The MCU is held (in reset or a bootloader) until this cycle; 0: it runs. */
static avr_cycle_count_t held_until;
/* nano-old after a watchdog reset: the bootloader resets for ever. */
static uint8_t boot_looping;
static uint32_t boot_loops;
/* 64 KiB: a host that stalls for half a second (a loaded CI machine) loses
 * nothing; a USB-serial chip has far less, but its host reads in the kernel. */
static uint8_t out_buf[65536];
static size_t out_len;
static uint8_t in_buf[4096];
static size_t in_len, in_pos;
static uint32_t cycles_per_byte;

/* Sample frames and their latency: the frame type is the byte after COBS's
 * first code byte. */
static uint32_t frame_pos;
static uint8_t frame_type;
static uint32_t sets_sent;
static uint64_t lat_max_ns, lat_sum_us;
static uint32_t lat_n;

static void uart_out(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	(void)param;
	uint8_t b = (uint8_t)value;
	if (host_present && out_len < sizeof out_buf)
		out_buf[out_len++] = b;
	if (trace && (frame_pos == 0 || b == 0))
		fprintf(stderr, "%llu uart %s\n", (unsigned long long)sim_ns() / 1000, b == 0 ? "end" : "start");
	if (b == 0) {
		if (frame_type == 0x83) {
			sets_sent++;
			/* simavr raises the byte when UDR is written; it is on the
			 * wire one byte time later. */
			uint64_t lat = sim_ns() + (uint64_t)cycles_per_byte * 1000000000ULL / freq - intb_fell_ns;
			if (lat > lat_max_ns)
				lat_max_ns = lat;
			lat_sum_us += lat / 1000;
			lat_n++;
		}
		frame_pos = 0;
		frame_type = 0;
	} else {
		if (frame_pos == 1)
			frame_type = b;
		frame_pos++;
	}
}

static void xon(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	(void)param;
	(void)value;
	uart_xon = 1;
}

static void xoff(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq;
	(void)param;
	(void)value;
	uart_xon = 0;
}

static void open_pty(void)
{
	int m = posix_openpt(O_RDWR | O_NOCTTY | O_NONBLOCK);
	if (m < 0 || grantpt(m) || unlockpt(m))
		die("posix_openpt");
	const char *name = ptsname(m);
	if (!name)
		die("ptsname");
	/* Raw from the start: a cooked slave would echo the bridge's own bytes
	 * back to it before the host sets its modes. */
	int s = open(name, O_RDWR | O_NOCTTY);
	if (s < 0)
		die("opening the pty slave");
	struct termios t;
	if (tcgetattr(s, &t) == 0) {
		cfmakeraw(&t);
		/* A USB-serial tty starts with HUPCL set (a pty does not): its last
		 * close drops DTR, and the next open resets the board. */
		t.c_cflag |= HUPCL;
		tcsetattr(s, TCSANOW, &t);
	}
	close(s);
	pty_master = m;
	host_present = 0;
	hupcl_at_close = 1;
	out_len = 0;
	in_len = in_pos = 0;
	send_req(OP_PTY, 0, (const uint8_t *)name, (uint8_t)strlen(name));
}

/* Moves bytes between the pty and the UART. A master whose slave no process
 * has open reads EIO: the host is away, and the bridge's bytes go nowhere, as
 * they would on a USB-serial chip with no port open. */
static void pump_pty(void)
{
	if (pty_master < 0) {
		if (reopen_at_ns && wall_ns() >= reopen_at_ns) {
			reopen_at_ns = 0;
			open_pty();
		}
		return;
	}
	if (in_pos >= in_len) {
		uint8_t was = host_present;
		ssize_t n = read(pty_master, in_buf, sizeof in_buf);
		if (n > 0) {
			host_present = 1;
			in_len = (size_t)n;
			in_pos = 0;
		} else if (n < 0 && errno == EAGAIN) {
			host_present = 1;
		} else if (n < 0 && errno == EIO) {
			host_present = 0;
		}
		if (was && !host_present) {
			struct termios t;
			hupcl_at_close = tcgetattr(pty_master, &t) == 0 && (t.c_cflag & HUPCL);
		}
		if (!was && host_present) {
			opens++;
			send_event(EV_OPEN, opens);
			/* The open raised DTR; it was low only if the last close dropped it. */
			if (board != BOARD_BARE && hupcl_at_close)
				board_reset(RC_EXTERNAL);
		}
	}
	if (held_until && in_pos < in_len) {
		/* No ELF runs to take them: a bootloader reads them (Optiboot 4.4
		 * erases flash page 0 on a stray 'd' and three bytes). */
		bootloader_rx_bytes += (uint32_t)(in_len - in_pos);
		send_event(EV_BOOTLOADER_RX, bootloader_rx_bytes);
		in_pos = in_len;
	}
	uint32_t fed = 0;
	while (uart_xon && in_pos < in_len) {
		avr_raise_irq(uart_in, in_buf[in_pos++]);
		fed++;
	}
	if (fed && trace)
		fprintf(stderr, "%llu rx %u bytes\n", (unsigned long long)sim_ns() / 1000, fed);
	if (fed) {
		uint8_t d[4] = { (uint8_t)fed, (uint8_t)(fed >> 8), (uint8_t)(fed >> 16), (uint8_t)(fed >> 24) };
		send_req(OP_RX, 0, d, sizeof d);
	}
	if (out_len > 0) {
		if (host_present) {
			ssize_t w = write(pty_master, out_buf, out_len);
			if (w > 0) {
				memmove(out_buf, out_buf + w, out_len - (size_t)w);
				out_len -= (size_t)w;
			} else if (w < 0 && errno != EAGAIN) {
				out_len = 0;
			}
		} else {
			out_len = 0;
		}
	}
}

/* --- idle cycles, stack -------------------------------------------------- */

static uint64_t idle_cycles;

static void sleep_hook(avr_t *a, avr_cycle_count_t how_long)
{
	(void)a;
	/* avr_run adds 1 + how_long cycles while asleep: all of them idle. The
	 * default hook would usleep here; this harness throttles in its loop. */
	idle_cycles += how_long + 1;
}

/* The firmware paints the free RAM between .bss and the stack with 0xC5
 * (bridge/stack.c). The stack has reached down to just above the first run of
 * 16 painted bytes found going down from RAMEND. */
static uint32_t stack_used(void)
{
	uint32_t ramend = avr->ramend;
	uint32_t run = 0;
	for (uint32_t a = ramend; a > 0x100; a--) {
		if (avr->data[a] == 0xC5) {
			if (++run == 16)
				return ramend - (a + 15);
		} else {
			run = 0;
		}
	}
	return ramend - 0x100;
}

/* --- the board ----------------------------------------------------------- */

/* Writes an I/O register through simavr's own handler, as an instruction would. */
static void io_write(uint16_t addr, uint8_t v)
{
	avr_io_addr_t a = AVR_DATA_TO_IO(addr);
	if (avr->io[a].w.c)
		avr->io[a].w.c(avr, addr, v, avr->io[a].w.param);
	else
		avr->data[addr] = v;
}

/* What the bootloader leaves when it jumps to the ELF. */
static uint8_t flags_at_start;

/* The pins after a reset: INTB as the model says, the bus pulled up. The
 * reset cleared the port's input latch; simavr passes a pin's level on only
 * when it changes, so each is driven to the other level first (INT0 is off
 * until the firmware clears its flag and enables it). */
static void repins(void)
{
	avr_raise_irq(intb_pin, !intb_level);
	avr_raise_irq(intb_pin, intb_level);
	uint8_t sda = sda_held ? 0 : 1;
	avr_raise_irq(sda_pin, !sda);
	avr_raise_irq(sda_pin, sda);
}

/* A reset of the MCU (the harness's own; `already` when simavr's watchdog
 * has just done it), then the fuses' delay and the bootloader's time. */
static void board_reset_at(uint8_t cause, int already)
{
	if (!already)
		avr_reset(avr);
	/* A transfer the reset cut short reaches no slave. */
	wlen = 0;
	wrote_first = 0;
	selected = 0;
	/* r2 is what the last program left; Optiboot 4.4 and ATmegaBOOT hand nothing over. */
	avr->data[2] = 0;
	if (cause == RC_POWER_ON) {
		/* RAM after power-up is not zero: .noinit must not be trusted. */
		for (uint32_t a = 0x100; a <= avr->ramend; a++)
			avr->data[a] = (uint8_t)(a * 37u + 0x5Au);
		boot_looping = 0;
	}
	static const uint8_t flag_of[] = { [RC_POWER_ON] = PORF, [RC_EXTERNAL] = EXTRF, [RC_BROWN_OUT] = BORF, [RC_WATCHDOG] = WDRF };
	uint8_t flags = flag_of[cause];
	send_event(EV_RESET, cause);
	if (trace)
		fprintf(stderr, "%llu board: reset, cause %d\n", (unsigned long long)sim_ns() / 1000, cause);
	repins();
	if (board == BOARD_BARE) {
		avr->data[MCUSR_ADDR] = flags;
		held_until = 0;
		return;
	}
	uint64_t hold_ms = RESET_DELAY_MS;
	if (board == BOARD_UNO) {
		/* Optiboot 4.4: only an external reset enters the bootloader, which
		 * ends in its own watchdog reset (and the delay again). */
		if (flags & EXTRF)
			hold_ms += boot_ms + RESET_DELAY_MS;
		flags_at_start = 0;
	} else {
		hold_ms += boot_ms;
		flags_at_start = flags;
		if (flags & WDRF)
			boot_looping = 1;
	}
	avr->data[MCUSR_ADDR] = 0;
	held_until = avr->cycle + ns_to_cycles(hold_ms * 1000000ULL);
}

static void board_reset(uint8_t cause)
{
	board_reset_at(cause, 0);
}

/* The hold is over: the bootloader jumps to the ELF at 0, or (nano-old
 * after a watchdog reset) the watchdog resets it again. */
static void board_release(void)
{
	if (boot_looping) {
		boot_loops++;
		send_event(EV_BOOT_LOOPS, boot_loops);
		held_until = avr->cycle + ns_to_cycles(BOOT_LOOP_MS * 1000000ULL);
		return;
	}
	held_until = 0;
	/* The bootloader turned its watchdog off (simavr's restarts it at 15 ms
	 * after a watchdog reset): WDRF cleared first, as the part requires. */
	avr->data[MCUSR_ADDR] = 0;
	io_write(WDTCSR_ADDR, WDCE | WDE);
	io_write(WDTCSR_ADDR, 0);
	avr->data[MCUSR_ADDR] = flags_at_start;
	avr->data[2] = 0;
	avr->pc = 0;
	if (trace)
		fprintf(stderr, "%llu board: the ELF starts, MCUSR %02x\n", (unsigned long long)sim_ns() / 1000, flags_at_start);
}

/* --- main ---------------------------------------------------------------- */

static volatile sig_atomic_t stop;

static void on_signal(int s)
{
	(void)s;
	stop = 1;
}

int main(int argc, char **argv)
{
	const char *elf = NULL, *socket_path = NULL;
	for (int i = 1; i + 1 < argc; i += 2) {
		if (!strcmp(argv[i], "--elf")) {
			elf = argv[i + 1];
		} else if (!strcmp(argv[i], "--socket")) {
			socket_path = argv[i + 1];
		} else if (!strcmp(argv[i], "--board")) {
			if (!strcmp(argv[i + 1], "uno"))
				board = BOARD_UNO;
			else if (!strcmp(argv[i + 1], "nano-old"))
				board = BOARD_NANO_OLD;
			else if (!strcmp(argv[i + 1], "bare"))
				board = BOARD_BARE;
			else {
				fprintf(stderr, "harness: --board is uno, nano-old or bare, not %s\n", argv[i + 1]);
				return 2;
			}
		} else if (!strcmp(argv[i], "--twi")) {
			if (!strcmp(argv[i + 1], "real"))
				twi_real = 1;
			else if (!strcmp(argv[i + 1], "simavr"))
				twi_real = 0;
			else {
				fprintf(stderr, "harness: --twi is real or simavr, not %s\n", argv[i + 1]);
				return 2;
			}
		} else if (!strcmp(argv[i], "--twi-rise-ns")) {
			char *end;
			unsigned long v = strtoul(argv[i + 1], &end, 10);
			if (*end || v > 10000) {
				fprintf(stderr, "harness: --twi-rise-ns is 0 to 10000, not %s\n", argv[i + 1]);
				return 2;
			}
			twi_rise_ns = (uint32_t)v;
		} else if (!strcmp(argv[i], "--boot-ms")) {
			char *end;
			unsigned long v = strtoul(argv[i + 1], &end, 10);
			if (*end || v > 60000) {
				fprintf(stderr, "harness: --boot-ms is 0 to 60000, not %s\n", argv[i + 1]);
				return 2;
			}
			boot_ms = (uint32_t)v;
		}
	}
	if (!elf || !socket_path) {
		fprintf(stderr, "usage: harness --elf FIRMWARE.elf --socket PATH [--board uno|nano-old|bare] [--boot-ms MS]\n");
		return 2;
	}
	trace = getenv("HARNESS_TRACE") != NULL;
	signal(SIGTERM, on_signal);
	signal(SIGINT, on_signal);
	signal(SIGPIPE, SIG_IGN);

	elf_firmware_t f;
	memset(&f, 0, sizeof f);
	if (elf_read_firmware(elf, &f)) {
		fprintf(stderr, "harness: cannot read %s\n", elf);
		return 2;
	}
	avr = avr_make_mcu_by_name("atmega328p");
	if (!avr) {
		fprintf(stderr, "harness: simavr has no atmega328p\n");
		return 2;
	}
	avr_init(avr);
	avr->frequency = 16000000;
	avr_load_firmware(avr, &f);
	freq = avr->frequency;
	/* A 5 V board: the ADC's reference is AVcc. */
	avr->vcc = avr->avcc = avr->aref = 5000;
	avr->sleep = sleep_hook;
	avr->log = LOG_ERROR;

	sock = socket(AF_UNIX, SOCK_STREAM, 0);
	struct sockaddr_un sa = { .sun_family = AF_UNIX };
	strncpy(sa.sun_path, socket_path, sizeof sa.sun_path - 1);
	if (sock < 0 || connect(sock, (struct sockaddr *)&sa, sizeof sa))
		die("connecting to the model's socket");

	/* UART0 on our pty; no echo of its bytes on stdout. */
	uint32_t flags = 0;
	avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
	flags &= ~AVR_UART_FLAG_STDIO;
	avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
	uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out, NULL);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), xon, NULL);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), xoff, NULL);
	cycles_per_byte = (uint32_t)(freq / 100000); /* 10 bits at 1 Mbaud */

	/* TWI to the model. */
	twi_in = avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_INPUT);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_OUTPUT), twi_msg, NULL);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_STATUS), twi_status, NULL);
	/* The TWI's own write handler on TWCR, wrapped for its real timing; its
	 * parameter is the TWI's state, which owns the step timer. */
	{
		avr_io_addr_t a = AVR_DATA_TO_IO(TWCR_ADDR);
		twcr_orig = avr->io[a].w.c;
		twcr_orig_param = avr->io[a].w.param;
		twi_dev = (avr_twi_t *)twcr_orig_param;
		if (!twcr_orig) {
			fprintf(stderr, "harness: simavr has no TWCR handler to wrap\n");
			return 2;
		}
		avr->io[a].w.c = twcr_write;
	}

	/* Pins: INTB released, the bus idle (both lines pulled high). */
	intb_pin = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 2);
	sda_pin = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), 4);
	scl_pin = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), 5);
	avr_raise_irq(intb_pin, 1);
	avr_raise_irq(sda_pin, 1);
	avr_irq_register_notify(scl_pin, scl_changed, NULL);
	for (int ch = 0; ch < 4; ch++)
		adc_pins[ch] = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + ch);

	open_pty();
	struct reply r;
	const char *name = ptsname(pty_master);
	transact(OP_HELLO, 0, (const uint8_t *)name, (uint8_t)strlen(name), &r);
	for (uint8_t i = 0; i < r.len; i++)
		present[r.data[i] & 0x7F] = 1;

	uint64_t wall0 = wall_ns();
	uint64_t next_pump = 0, next_tick = 0, next_report = 0;
	uint64_t idle_at_report = 0, cycle_at_report = 0;
	uint32_t sets_at_report = 0;
	/* Power-up: the reset delay, and no bootloader (neither runs on power-on). */
	if (board != BOARD_BARE) {
		/* ATmegaBOOT runs after every reset, power-on too; Optiboot 4.4 only after an external one. */
		uint64_t hold_ms = RESET_DELAY_MS + (board == BOARD_NANO_OLD ? boot_ms : 0);
		avr->data[MCUSR_ADDR] = 0;
		flags_at_start = board == BOARD_NANO_OLD ? PORF : 0;
		held_until = ns_to_cycles(hold_ms * 1000000ULL);
	} else {
		avr->data[MCUSR_ADDR] = PORF;
	}
	while (!stop) {
		if (reset_pending >= 0) {
			uint8_t cause = (uint8_t)reset_pending;
			reset_pending = -1;
			board_reset(cause);
		}
		if (held_until) {
			/* Time passes; the ELF does not run. */
			avr->cycle += 800;
			if (avr->cycle >= held_until)
				board_release();
		} else {
			int state = avr_run(avr);
			if (state == cpu_Done || state == cpu_Crashed) {
				fprintf(stderr, "harness: the AVR stopped (state %d) at pc 0x%04x\n", state, avr->pc);
				return 3;
			}
			if (avr->pc == 0 && avr->cycle > 0 && state == cpu_Running) {
				/* A reset: the AVR watchdog's (simavr sets WDRF), or a jump to 0. */
				if (avr->data[MCUSR_ADDR] & WDRF)
					board_reset_at(RC_WATCHDOG, 1);
				else
					send_event(EV_RESET, 0);
			}
		}
		uint64_t t = sim_ns();
		if (t < next_pump)
			continue;
		next_pump = t + 50000; /* every 50 us of AVR time */
		/* Throttle: the AVR may not run ahead of the wall clock. */
		uint64_t w = wall_ns() - wall0;
		if (t > w + 100000) {
			struct timespec ts = { 0, (long)(t - w) };
			nanosleep(&ts, NULL);
		}
		pump_pty();
		if (t >= next_tick) {
			/* Time moves on for the plant even when the bus is quiet. */
			next_tick = t + 5000000;
			tick();
		}
		if (t >= next_report) {
			next_report = t + 1000000000ULL;
			uint64_t dc = avr->cycle - cycle_at_report, di = idle_cycles - idle_at_report;
			uint32_t ds = sets_sent - sets_at_report;
			send_event(EV_STACK_USED, stack_used());
			send_event(EV_IDLE_PERMILLE, dc ? (uint32_t)(di * 1000 / dc) : 0);
			send_event(EV_IDLE_CYCLES_PER_SET, ds ? (uint32_t)(di / ds) : 0);
			send_event(EV_SETS, sets_sent);
			send_event(EV_LATENCY_MAX_NS, (uint32_t)lat_max_ns);
			send_event(EV_LATENCY_SUM, (uint32_t)lat_sum_us);
			send_event(EV_LATENCY_N, lat_n);
			lat_max_ns = 0;
			lat_sum_us = 0;
			lat_n = 0;
			cycle_at_report = avr->cycle;
			idle_at_report = idle_cycles;
			sets_at_report = sets_sent;
		}
	}
	return 0;
}
