#include "uart.h"

#include <avr/interrupt.h>
#include <avr/io.h>

#include "config.h"
#include "protocol.h"

#if TX_RING_SIZE != 256
#error "the TX ring's indices are uint8_t and wrap at 256"
#endif

static volatile uint8_t tx_ring[TX_RING_SIZE];
static volatile uint8_t tx_head; /* written by uart_send */
static volatile uint8_t tx_tail; /* written by the UDRE interrupt */

static volatile uint8_t rx_ring[RX_RING_SIZE];
static volatile uint8_t rx_head; /* written by the RX interrupt */
static volatile uint8_t rx_tail; /* written by uart_getc */

volatile uint16_t uart_rx_overruns;
uint16_t uart_tx_dropped;
static uint16_t tx_seq;

void uart_init(void)
{
	UCSR0A = _BV(U2X0);
	UBRR0 = (uint16_t)(F_CPU / (8UL * UART_BAUD) - 1);
	UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */
	UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
	/* A delimiter first: a reset that cut a frame short left the host's
	 * decoder holding its start, and without this the first frame after
	 * the reset (the Boot frame) would be decoded onto it and lost. */
	tx_ring[tx_head++] = 0;
	UCSR0B |= _BV(UDRIE0);
}

ISR(USART_RX_vect)
{
	uint8_t status = UCSR0A;
	uint8_t b = UDR0;
	uint8_t next = (uint8_t)((rx_head + 1) & (RX_RING_SIZE - 1));
	if ((status & (_BV(FE0) | _BV(DOR0))) || next == rx_tail) {
		/* A framing error or a lost byte breaks the frame it was in; the
		 * CRC or COBS check drops that frame and counts it. */
		uart_rx_overruns++;
		if (next == rx_tail)
			return;
	}
	rx_ring[rx_head] = b;
	rx_head = next;
}

ISR(USART_UDRE_vect)
{
	if (tx_tail == tx_head) {
		UCSR0B &= (uint8_t)~_BV(UDRIE0);
		return;
	}
	UDR0 = tx_ring[tx_tail];
	tx_tail++;
}

int16_t uart_getc(void)
{
	if (rx_tail == rx_head)
		return -1;
	uint8_t b = rx_ring[rx_tail];
	rx_tail = (uint8_t)((rx_tail + 1) & (RX_RING_SIZE - 1));
	return b;
}

uint8_t uart_rx_available(void)
{
	return rx_tail != rx_head;
}

uint8_t uart_tx_pending(void)
{
	return (uint8_t)(tx_head - tx_tail);
}

uint8_t uart_send(uint8_t type, const uint8_t *payload, uint8_t len)
{
	uint8_t body[4 + TX_PAYLOAD_MAX + 2];
	if (len > TX_PAYLOAD_MAX)
		len = TX_PAYLOAD_MAX;
	uint16_t seq = tx_seq++;
	body[0] = type;
	put_u16(body + 1, seq);
	body[3] = len;
	for (uint8_t i = 0; i < len; i++)
		body[4 + i] = payload[i];
	uint8_t n = (uint8_t)(4 + len);
	uint16_t crc = 0xFFFF;
	for (uint8_t i = 0; i < n; i++)
		crc = crc16_update(crc, body[i]);
	put_u16(body + n, crc);
	n = (uint8_t)(n + 2);
	/* COBS adds one byte per 254 plus one, and the delimiter one more: a
	 * body under 254 bytes needs n + 2. */
	uint8_t free_bytes = (uint8_t)(255 - (uint8_t)(tx_head - tx_tail));
	if (free_bytes < (uint8_t)(n + 2)) {
		uart_tx_dropped++;
		return 0;
	}
	uint8_t head = tx_head;
	uint8_t code_at = head++;
	uint8_t code = 1;
	for (uint8_t i = 0; i < n; i++) {
		if (body[i] == 0) {
			tx_ring[code_at] = code;
			code_at = head++;
			code = 1;
		} else {
			tx_ring[head++] = body[i];
			code++;
		}
	}
	tx_ring[code_at] = code;
	tx_ring[head++] = 0;
	tx_head = head; /* one byte: written atomically */
	UCSR0B |= _BV(UDRIE0);
	return 1;
}
