/*
 * The bridge protocol, version 2 (docs/bridge-protocol.md): message codes,
 * CRC-16/CCITT-FALSE, COBS framing. This is the firmware's side of the
 * protocol; the host's is device/src/protocol/ in the Rust workspace, and
 * the in-the-loop tests replay that page's byte examples to this code.
 */
#ifndef BRIDGE_PROTOCOL_H
#define BRIDGE_PROTOCOL_H

#include <stdint.h>

/* Overridable only so that a test can build a firmware the host must refuse. */
#ifndef PROTOCOL_VERSION
#define PROTOCOL_VERSION 2
#endif

/* host -> bridge */
#define MSG_IDENTIFY 0x01
#define MSG_WRITE_REGISTER 0x02
#define MSG_READ_REGISTER 0x03
#define MSG_START_STREAM 0x04
#define MSG_STOP_STREAM 0x05
#define MSG_SET_OUTPUTS 0x06
#define MSG_HEARTBEAT 0x07
#define MSG_CONFIGURE_WATCHDOG 0x08
#define MSG_GET_STATUS 0x09
#define MSG_SELECT_CHIP 0x0A
#define MSG_READ_DAC 0x0B
#define MSG_PERSIST_DAC_SAFE 0x0C
#define MSG_SCAN_BUS 0x0D

/* bridge -> host */
#define MSG_IDENTIFY_REPLY 0x81
#define MSG_REGISTER_VALUE 0x82
#define MSG_SAMPLE 0x83
#define MSG_ACK 0x84
#define MSG_ERROR 0x85
#define MSG_STATUS 0x86
#define MSG_BOOT 0x87
#define MSG_DAC_STATE 0x88
#define MSG_BUS_SCAN 0x89

/* Error codes */
#define ERR_UNKNOWN_TYPE 1
#define ERR_BAD_LENGTH 2
#define ERR_BAD_ARGUMENT 3
#define ERR_I2C 4
#define ERR_WATCHDOG 5
#define ERR_OVERFLOW 6
#define ERR_NO_DATA_READY 7
#define ERR_I2C_BUS_RECOVERED 8
#define ERR_DAC 9

/* Boot reset causes (docs/bridge-protocol.md, Boot) */
#define RESET_UNKNOWN 0
#define RESET_POWER_ON 1
#define RESET_EXTERNAL 2
#define RESET_BROWN_OUT 3
#define RESET_WATCHDOG 4
#define RESET_WATCHDOG_FIRMWARE 5

/* Capabilities */
#define CAP_LDC1614 (1UL << 0)
#define CAP_REGULATORS (1UL << 1)
#define CAP_OUTPUT_WATCHDOG (1UL << 2)

/* Sample flags */
#define FLAG_LATE_READ (1 << 0)
#define FLAG_MISSED_EDGE (1 << 1)

/* The largest payload the protocol allows, and the largest the firmware sends
 * (Status: 44 bytes). */
#define PAYLOAD_MAX 200
#define TX_PAYLOAD_MAX 44

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection; check value
 * over "123456789" is 0x29B1. */
uint16_t crc16_update(uint16_t crc, uint8_t byte);

/* A received frame's body after COBS decoding and its CRC check. */
struct frame {
	uint8_t type;
	uint16_t seq;
	uint8_t len;
	const uint8_t *payload;
};

/* COBS-decodes `n` bytes of `in` (one block, without its 0x00) into `out`
 * (at least n bytes) and checks the length and CRC. Returns 0 and fills
 * `f` (its payload points into `out`), or -1 for a malformed block. */
int frame_decode(const uint8_t *in, uint8_t n, uint8_t *out, struct frame *f);

/* Little-endian field helpers. */
static inline uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }
static inline uint32_t get_u32(const uint8_t *p)
{
	return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static inline uint8_t *put_u16(uint8_t *p, uint16_t v)
{
	p[0] = (uint8_t)v;
	p[1] = (uint8_t)(v >> 8);
	return p + 2;
}
static inline uint8_t *put_u32(uint8_t *p, uint32_t v)
{
	p[0] = (uint8_t)v;
	p[1] = (uint8_t)(v >> 8);
	p[2] = (uint8_t)(v >> 16);
	p[3] = (uint8_t)(v >> 24);
	return p + 4;
}

#endif
