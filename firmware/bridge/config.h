/*
 * The bridge's build-time configuration: the board, its pins, its I2C
 * addresses and its buffers. Everything a lab may need to change for its
 * own board is here; docs/hardware.md gives the wiring these defaults mean.
 */
#ifndef BRIDGE_CONFIG_H
#define BRIDGE_CONFIG_H

#ifndef F_CPU
#define F_CPU 16000000UL /* Arduino Uno / Nano: a 16 MHz crystal or resonator */
#endif

/* The firmware's version, reported by IdentifyReply. */
#define FIRMWARE_MAJOR 0
#define FIRMWARE_MINOR 2
#define FIRMWARE_PATCH 0

/* The UART: 1 000 000 baud, 8N1, with U2X: UBRR = F_CPU / (8 * baud) - 1 = 1,
 * an exact divisor (0 % error) at 16 MHz. The Uno's ATmega16U2 and the
 * Nano clones' CH340 both carry it (docs/hardware.md, "Baud rate"). */
#ifndef UART_BAUD
#define UART_BAUD 1000000UL
#endif

/* I2C: hardware TWI at 400 kHz (fast mode: TWBR = (F_CPU / f - 16) / 2 = 12). */
#define TWI_HZ 400000UL
/* The LDC1614's 7-bit address at power-up (ADDR low); SelectChip may pick 0x2B. */
#define LDC_ADDRESS_LOW 0x2A
#define LDC_ADDRESS_HIGH 0x2B
/* The MCP4728's 7-bit address: 0x60 with its address bits at the factory
 * default (A2..A0 = 000); a part reprogrammed to another sets it here. */
#ifndef DAC_ADDRESS
#define DAC_ADDRESS 0x60
#endif
/* One TWI step (a START, an address or a data byte) that has not finished
 * within this long means a stuck bus: at 400 kHz a byte takes 22.5 us. */
#define TWI_STEP_TIMEOUT_US 1000UL

/* Output watchdog at power-up: 250 ms, safe counts 0 (0 Pa gauge, vented). */
#define WATCHDOG_DEFAULT_MS 250
/* A DAC write that fails is tried this many times in all before it is
 * reported as failed (a NACK while the MCP4728's EEPROM is busy, a
 * disturbed bus). */
#define DAC_WRITE_TRIES 3
/* No data-ready edge for more than this many set periods while streaming:
 * Error NO_DATA_READY, after which the host re-configures the chip. */
#define NO_DATA_READY_PERIODS 2
/* Status frames while streaming, every this many ms. */
#define STATUS_INTERVAL_MS 100
/* Samples are stamped in the INTB interrupt; the firmware's own latency
 * before the first I2C read is measured, not assumed. */

/* Buffers (the ATmega328P has 2 KiB of RAM). The TX ring holds seven sample
 * frames (35 bytes each); the RX ring a burst of host commands while a set is
 * being read (about 1 ms, 100 bytes at 1 Mbaud). */
#define TX_RING_SIZE 256 /* a power of two */
#define RX_RING_SIZE 128 /* a power of two */
/* The longest host frame is ConfigureWatchdog: 4 + 10 + 2 = 16 bytes of body,
 * 17 encoded. Anything longer is not a host message and is dropped. */
#define RX_FRAME_MAX 32

/* Pins (ATmega328P port/bit, Arduino Uno pin in brackets):
 *   INTB of the LDC1614  PD2 / INT0 [D2], falling edge, internal pull-up on
 *   SDA                  PC4 [A4], SCL PC5 [A5], 4.7 k pull-ups to 3.3 V
 *   regulator monitors   ADC0..ADC3 [A0..A3] (optional), 0-5 V: a 0-10 V
 *                        monitor through a 2:1 divider */

#endif
