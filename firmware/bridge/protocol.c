/* CRC and COBS decoding for received frames; encoding is in uart.c, which
 * COBS-encodes straight into the TX ring. */
#include "protocol.h"

#include <avr/pgmspace.h>

/* Four bits at a time from a 16-entry table (32 bytes of flash): about a
 * quarter of the cycles of the bitwise loop, which matters at 33 bytes a
 * sample and 491 samples a second. Entry n is the CRC of the nibble n. */
static const uint16_t crc_nibble[16] PROGMEM = {
	0x0000, 0x1021, 0x2042, 0x3063, 0x4084, 0x50A5, 0x60C6, 0x70E7,
	0x8108, 0x9129, 0xA14A, 0xB16B, 0xC18C, 0xD1AD, 0xE1CE, 0xF1EF,
};

uint16_t crc16_update(uint16_t crc, uint8_t byte)
{
	crc = (uint16_t)((crc << 4) ^ pgm_read_word(&crc_nibble[((crc >> 12) ^ (byte >> 4)) & 0x0F]));
	crc = (uint16_t)((crc << 4) ^ pgm_read_word(&crc_nibble[((crc >> 12) ^ (byte & 0x0F)) & 0x0F]));
	return crc;
}

int frame_decode(const uint8_t *in, uint8_t n, uint8_t *out, struct frame *f)
{
	/* COBS: each code byte c says c - 1 data bytes follow, then a zero
	 * unless c is 0xFF or the block ends. */
	uint8_t o = 0;
	uint8_t i = 0;
	while (i < n) {
		uint8_t code = in[i++];
		if (code == 0 || (uint16_t)i + code - 1 > n)
			return -1;
		for (uint8_t k = 1; k < code; k++)
			out[o++] = in[i++];
		if (code != 0xFF && i < n)
			out[o++] = 0;
	}
	/* type, seq, len, payload, crc */
	if (o < 6 || out[3] != (uint8_t)(o - 6))
		return -1;
	uint16_t crc = 0xFFFF;
	for (uint8_t k = 0; k < o - 2; k++)
		crc = crc16_update(crc, out[k]);
	if (crc != get_u16(out + o - 2))
		return -1;
	f->type = out[0];
	f->seq = get_u16(out + 1);
	f->len = out[3];
	f->payload = out + 4;
	return 0;
}
