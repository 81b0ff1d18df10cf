/*
 * The UART to the host: interrupt-driven both ways, so that sending a frame
 * only copies it into a ring and never holds up the next read of the chip.
 */
#ifndef BRIDGE_UART_H
#define BRIDGE_UART_H

#include <stdint.h>

void uart_init(void);

/* The next received byte, or -1 when none is waiting. */
int16_t uart_getc(void);

/* Frames the message (type, this sender's seq, payload, CRC), COBS-encodes
 * it and queues it with its 0x00 delimiter. A frame that does not fit the
 * ring whole is dropped, and its seq is still used, so the host sees the gap
 * (the UART drains 100 bytes per ms, so only a wedged UART fills it).
 * Returns 1 when queued, 0 when dropped. */
uint8_t uart_send(uint8_t type, const uint8_t *payload, uint8_t len);

/* Whether a received byte is waiting. */
uint8_t uart_rx_available(void);

/* Bytes still waiting to be sent. */
uint8_t uart_tx_pending(void);

/* Counters: host bytes lost because the RX ring was full, frames dropped. */
extern volatile uint16_t uart_rx_overruns;
extern uint16_t uart_tx_dropped;

#endif
