/* UART byte I/O HAL: UART0 is the radio link, UART1 the bench wire. Non-blocking, polled. */
#ifndef UART_H
#define UART_H
#include <stdint.h>

typedef enum { UART_RADIO = 0, UART_WIRE = 1 } uart_port_t;

void uart_init(uart_port_t port, uint32_t baud);
/* up to cap received bytes into buf; returns the count (0 if none waiting) */
int uart_read(uart_port_t port, uint8_t *buf, int cap);
/* as many of the len bytes as the tx FIFO takes now; returns the count */
int uart_write(uart_port_t port, const uint8_t *buf, int len);

#endif
