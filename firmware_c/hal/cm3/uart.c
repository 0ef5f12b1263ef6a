/* UART0 and UART1 of the LM3S6965 (PL011-like): 8N1, FIFOs on, polled. */
#include "uart.h"
#include "cm3_regs.h"

static uint32_t base_of(uart_port_t port) { return port == UART_WIRE ? UART1_BASE : UART0_BASE; }

void uart_init(uart_port_t port, uint32_t baud)
{
    /* divisor = CPU_HZ / (16 baud), fractional part in 1/64 */
    uint32_t div64 = (CPU_HZ * 4u + baud / 2u) / baud;
    uint32_t base = base_of(port);
    if (port == UART_WIRE) {
        SYSCTL_RCGC1 |= 2u;                /* UART1 clock */
        SYSCTL_RCGC2 |= 8u;                /* GPIOD clock */
        GPIO_AFSEL(GPIOD_BASE) |= 0xCu;    /* PD2 = U1RX, PD3 = U1TX */
        GPIO_DEN(GPIOD_BASE) |= 0xCu;
    } else {
        SYSCTL_RCGC1 |= 1u;                /* UART0 clock */
        SYSCTL_RCGC2 |= 1u;                /* GPIOA clock */
        GPIO_AFSEL(GPIOA_BASE) |= 0x3u;    /* PA0 = U0RX, PA1 = U0TX */
        GPIO_DEN(GPIOA_BASE) |= 0x3u;
    }
    UART_CTL(base) = 0u;
    UART_IBRD(base) = div64 / 64u;
    UART_FBRD(base) = div64 % 64u;
    UART_LCRH(base) = 0x70u;               /* 8 bits, FIFO enable */
    UART_CTL(base) = 0x301u;               /* RXE | TXE | UARTEN */
}

int uart_read(uart_port_t port, uint8_t *buf, int cap)
{
    uint32_t base = base_of(port);
    int n = 0;
    while (n < cap && !(UART_FR(base) & UART_FR_RXFE)) {
        buf[n++] = (uint8_t)UART_DR(base);
    }
    return n;
}

int uart_write(uart_port_t port, const uint8_t *buf, int len)
{
    uint32_t base = base_of(port);
    int n = 0;
    while (n < len && !(UART_FR(base) & UART_FR_TXFF)) {
        UART_DR(base) = buf[n++];
    }
    return n;
}
