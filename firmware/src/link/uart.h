/* UART0 with interrupt-driven receive and transmit rings (docs/firmware.md, "The link
 * layer").
 *
 * AVR: USART_RX_vect stores each received byte in the receive ring; USART_UDRE_vect
 * moves the transmit ring into UDR0 and switches itself off when the ring is empty.
 * Native builds (firmware/src/native/) have the same rings; the board program moves bytes
 * between them and its pseudo-terminal with the uart_native_* calls.
 *
 * Each ring is single-producer/single-consumer with one-byte indices that count
 * modulo 256 (the sizes are powers of two dividing 256): the producer writes only the
 * head, the consumer only the tail, each publishes its index after the data, so no
 * byte needs interrupts off. Sizes for the Uno's 2 KiB: the receive ring holds about
 * 2.5 ms of bytes at 250000 baud (longer than any control tick plus one frame's
 * processing), the transmit ring two of the largest frames.
 *
 * Baud: LINK_BAUD (default LINK_DEFAULT_BAUD of the protocol table: 250000, exact at
 * 16 MHz). U2X is used only when it gives a smaller rate error (e.g. 115200); otherwise
 * the 16-sample receiver is kept, which tolerates more clock error and noise. */
#ifndef ARMLOOP_LINK_UART_H
#define ARMLOOP_LINK_UART_H

#include <stdint.h>

#include "armloop_protocol.h"

#ifndef LINK_BAUD
#define LINK_BAUD LINK_DEFAULT_BAUD
#endif

/* The receive ring's size comes from the build (codegen/firmware_build.py, uart_rx_size:
 * from the link's byte rate, the transmit backlog that holds the reader back and the
 * board's RAM); 64 bytes unless it says otherwise. */
#ifndef UART_RX_SIZE
#define UART_RX_SIZE 64u
#endif
#define UART_TX_SIZE 128u

#if (UART_RX_SIZE & (UART_RX_SIZE - 1u)) || (UART_TX_SIZE & (UART_TX_SIZE - 1u)) || \
    UART_RX_SIZE > 128u || UART_TX_SIZE > 128u
#error "UART ring sizes must be powers of two of at most 128"
#endif

/* Bytes the receive ring had no room for since boot (saturates at 255; for the rig). */
extern volatile uint8_t uart_rx_dropped;

/* Set up UART0 (8N1, LINK_BAUD) and its interrupts; rings empty. */
void uart_init(void);
/* Take the oldest received byte: 1 and *byte, or 0 when none is waiting. */
uint8_t uart_getc(uint8_t *byte);
/* Bytes waiting in the receive ring. */
uint8_t uart_rx_waiting(void);
/* Free bytes in the transmit ring. */
uint8_t uart_tx_free(void);
/* Queue all n bytes for sending (1), or none of them when they do not fit (0). */
uint8_t uart_write(const uint8_t *data, uint8_t n);
/* Nothing waits in the transmit ring. */
uint8_t uart_tx_empty(void);

#ifndef __AVR__
/* Native backend: the board program's side of the rings. */
uint8_t uart_native_rx_free(void);          /* room in the receive ring */
uint8_t uart_native_rx_put(uint8_t byte);   /* 0 when the ring is full (byte dropped) */
uint8_t uart_native_tx_peek(uint8_t *buf, uint8_t cap); /* copy what waits, no removal */
void uart_native_tx_drop(uint8_t n);        /* remove n bytes that were sent */
#endif

#endif
