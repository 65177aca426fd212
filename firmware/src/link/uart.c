/* UART0 rings: see uart.h. */
#include "uart.h"

#define UART_BARRIER() __asm__ __volatile__("" ::: "memory")

static uint8_t rx_buf[UART_RX_SIZE];
volatile uint8_t uart_rx_dropped; /* bytes the full ring dropped (saturates at 255) */
static volatile uint8_t rx_head; /* written by the receiver (ISR / native backend) */
static volatile uint8_t rx_tail; /* written by uart_getc */
static uint8_t tx_buf[UART_TX_SIZE];
static volatile uint8_t tx_head; /* written by uart_write */
static volatile uint8_t tx_tail; /* written by the transmitter (ISR / native backend) */

#if defined(__AVR__)
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

/* UART0's vectors: USART_* on the ATmega328P, USART0_* on the ATmega2560. */
#if defined(USART0_RX_vect)
#define UART0_RX_VECT USART0_RX_vect
#define UART0_UDRE_VECT USART0_UDRE_vect
#else
#define UART0_RX_VECT USART_RX_vect
#define UART0_UDRE_VECT USART_UDRE_vect
#endif

/* UBRR for 16 and 8 samples per bit, rounded, and the rate each gives. */
#define UART_UBRR_16 ((F_CPU + 8UL * LINK_BAUD) / (16UL * LINK_BAUD) - 1UL)
#define UART_UBRR_8 ((F_CPU + 4UL * LINK_BAUD) / (8UL * LINK_BAUD) - 1UL)
#define UART_RATE_16 (F_CPU / (16UL * (UART_UBRR_16 + 1UL)))
#define UART_RATE_8 (F_CPU / (8UL * (UART_UBRR_8 + 1UL)))
#define UART_ERR(rate) ((rate) > LINK_BAUD ? (rate) - LINK_BAUD : LINK_BAUD - (rate))
#if UART_ERR(UART_RATE_8) < UART_ERR(UART_RATE_16)
#define UART_U2X 1
#define UART_UBRR UART_UBRR_8
#else
#define UART_U2X 0
#define UART_UBRR UART_UBRR_16
#endif

void uart_init(void)
{
    rx_head = rx_tail = 0;
    tx_head = tx_tail = 0;
    UBRR0 = (uint16_t)UART_UBRR;
    UCSR0A = UART_U2X ? _BV(U2X0) : 0;
    UCSR0C = (uint8_t)(_BV(UCSZ01) | _BV(UCSZ00)); /* 8N1 */
    UCSR0B = (uint8_t)(_BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0));
}

/* The two handlers nest inside the control tick (a byte each way every 40 us at 250000
 * baud), so they are written out: the C above each is what it does, the assembler saves
 * only the four registers and SREG it uses (gcc's prologue also saves r0, r1, RAMPZ and
 * more; ~30 cycles a byte each). The index arithmetic is 8-bit: sizes of at most 128.
 *
 * RX:  b = UDR0; h = rx_head;
 *      if ((uint8_t)(h - rx_tail) < UART_RX_SIZE) { rx_buf[h & (SIZE-1)] = b; rx_head = h + 1; }
 *      else if (uart_rx_dropped != 0xFF) uart_rx_dropped++;   (a full ring drops the byte:
 *      the CRC sees it) */
ISR(UART0_RX_VECT, ISR_NAKED)
{
    __asm__ __volatile__(
        "push r24\n\t"
        "in r24, __SREG__\n\t"
        "push r24\n\t"
        "push r25\n\t"
        "push r30\n\t"
        "push r31\n\t"
        "lds r25, %[udr]\n\t"
        "lds r30, %[head]\n\t"
        "lds r24, %[tail]\n\t"
        "mov r31, r30\n\t"
        "sub r31, r24\n\t"
        "cpi r31, %[size]\n\t"
        "brsh 1f\n\t"
        "mov r24, r30\n\t"
        "subi r24, 0xFF\n\t"
        "andi r30, %[mask]\n\t"
        "ldi r31, 0\n\t"
        "subi r30, lo8(-(%[buf]))\n\t"
        "sbci r31, hi8(-(%[buf]))\n\t"
        "st Z, r25\n\t"
        "sts %[head], r24\n\t"
        "rjmp 2f\n"
        "1:\n\t"
        "lds r24, %[dropped]\n\t"
        "cpi r24, 0xFF\n\t"
        "breq 2f\n\t"
        "subi r24, 0xFF\n\t"
        "sts %[dropped], r24\n"
        "2:\n\t"
        "pop r31\n\t"
        "pop r30\n\t"
        "pop r25\n\t"
        "pop r24\n\t"
        "out __SREG__, r24\n\t"
        "pop r24\n\t"
        "reti"
        :
        : [udr] "n"(_SFR_MEM_ADDR(UDR0)), [head] "i"(&rx_head), [tail] "i"(&rx_tail),
          [buf] "i"(rx_buf), [dropped] "i"(&uart_rx_dropped), [size] "M"(UART_RX_SIZE),
          [mask] "M"(UART_RX_SIZE - 1u));
}

/* UDRE: t = tx_tail;
 *       if (t == tx_head) UCSR0B &= ~_BV(UDRIE0);   (nothing to send: the kick re-enables)
 *       else { UDR0 = tx_buf[t & (SIZE-1)]; tx_tail = t + 1; } */
ISR(UART0_UDRE_VECT, ISR_NAKED)
{
    __asm__ __volatile__(
        "push r24\n\t"
        "in r24, __SREG__\n\t"
        "push r24\n\t"
        "push r25\n\t"
        "push r30\n\t"
        "push r31\n\t"
        "lds r30, %[tail]\n\t"
        "lds r24, %[head]\n\t"
        "cp r30, r24\n\t"
        "breq 1f\n\t"
        "mov r24, r30\n\t"
        "subi r24, 0xFF\n\t"
        "andi r30, %[mask]\n\t"
        "ldi r31, 0\n\t"
        "subi r30, lo8(-(%[buf]))\n\t"
        "sbci r31, hi8(-(%[buf]))\n\t"
        "ld r25, Z\n\t"
        "sts %[udr], r25\n\t"
        "sts %[tail], r24\n\t"
        "rjmp 2f\n"
        "1:\n\t"
        "lds r24, %[ucsrb]\n\t"
        "andi r24, %[noudrie]\n\t"
        "sts %[ucsrb], r24\n"
        "2:\n\t"
        "pop r31\n\t"
        "pop r30\n\t"
        "pop r25\n\t"
        "pop r24\n\t"
        "out __SREG__, r24\n\t"
        "pop r24\n\t"
        "reti"
        :
        : [udr] "n"(_SFR_MEM_ADDR(UDR0)), [ucsrb] "n"(_SFR_MEM_ADDR(UCSR0B)),
          [noudrie] "n"(0xFF & ~_BV(UDRIE0)), [head] "i"(&tx_head), [tail] "i"(&tx_tail),
          [buf] "i"(tx_buf), [mask] "M"(UART_TX_SIZE - 1u));
}

static void tx_kick(void)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        UCSR0B = (uint8_t)(UCSR0B | _BV(UDRIE0));
    }
}
#else
void uart_init(void)
{
    rx_head = rx_tail = 0;
    tx_head = tx_tail = 0;
}

static void tx_kick(void)
{
}

uint8_t uart_native_rx_free(void)
{
    return (uint8_t)(UART_RX_SIZE - (uint8_t)(rx_head - rx_tail));
}

uint8_t uart_native_rx_put(uint8_t byte)
{
    uint8_t h = rx_head;
    if ((uint8_t)(h - rx_tail) >= UART_RX_SIZE) {
        return 0;
    }
    rx_buf[h & (UART_RX_SIZE - 1u)] = byte;
    UART_BARRIER();
    rx_head = (uint8_t)(h + 1u);
    return 1;
}

uint8_t uart_native_tx_peek(uint8_t *buf, uint8_t cap)
{
    uint8_t t = tx_tail, n = 0;
    while (n < cap && (uint8_t)(t + n) != tx_head) {
        buf[n] = tx_buf[(uint8_t)(t + n) & (UART_TX_SIZE - 1u)];
        n++;
    }
    return n;
}

void uart_native_tx_drop(uint8_t n)
{
    UART_BARRIER();
    tx_tail = (uint8_t)(tx_tail + n);
}
#endif

uint8_t uart_getc(uint8_t *byte)
{
    uint8_t t = rx_tail;
    if (t == rx_head) {
        return 0;
    }
    UART_BARRIER();
    *byte = rx_buf[t & (UART_RX_SIZE - 1u)];
    UART_BARRIER();
    rx_tail = (uint8_t)(t + 1u);
    return 1;
}

uint8_t uart_rx_waiting(void)
{
    return (uint8_t)(rx_head - rx_tail);
}

uint8_t uart_tx_free(void)
{
    return (uint8_t)(UART_TX_SIZE - (uint8_t)(tx_head - tx_tail));
}

uint8_t uart_tx_empty(void)
{
    return tx_head == tx_tail;
}

uint8_t uart_write(const uint8_t *data, uint8_t n)
{
    uint8_t h = tx_head, i;
    if (n > uart_tx_free()) {
        return 0;
    }
    for (i = 0; i < n; i++) {
        tx_buf[(uint8_t)(h + i) & (UART_TX_SIZE - 1u)] = data[i];
    }
    UART_BARRIER(); /* the bytes are stored before the index that publishes them */
    tx_head = (uint8_t)(h + n);
    tx_kick();
    return 1;
}
