/* The few Cortex-M3 and LM3S6965 registers the HALs touch (datasheet addresses). */
#ifndef CM3_REGS_H
#define CM3_REGS_H
#include <stdint.h>

#define REG(addr) (*(volatile uint32_t *)(addr))

/* SysTick (ARMv7-M) */
#define SYST_CSR REG(0xE000E010u)
#define SYST_RVR REG(0xE000E014u)
#define SYST_CVR REG(0xE000E018u)
#define SYST_CSR_ENABLE 0x1u
#define SYST_CSR_TICKINT 0x2u
#define SYST_CSR_CLKSOURCE 0x4u

/* LM3S6965 system control; UART0 on PA0/PA1 (the radio), UART1 on PD2/PD3 (the wire) */
#define SYSCTL_RCGC1 REG(0x400FE104u)
#define SYSCTL_RCGC2 REG(0x400FE108u)
#define SYSCTL_USECRL REG(0x400FE140u)   /* flash timing: CPU clock in MHz - 1 */
#define GPIO_AFSEL(base) REG((base) + 0x420u)
#define GPIO_DEN(base) REG((base) + 0x51Cu)
#define GPIOA_BASE 0x40004000u
#define GPIOD_BASE 0x40007000u
#define UART0_BASE 0x4000C000u
#define UART1_BASE 0x4000D000u
#define UART_DR(base) REG((base) + 0x000u)
#define UART_FR(base) REG((base) + 0x018u)
#define UART_IBRD(base) REG((base) + 0x024u)
#define UART_FBRD(base) REG((base) + 0x028u)
#define UART_LCRH(base) REG((base) + 0x02Cu)
#define UART_CTL(base) REG((base) + 0x030u)
#define UART_FR_RXFE 0x10u
#define UART_FR_TXFF 0x20u

/* LM3S6965 flash controller: 1 KiB pages, one 32-bit word programmed at a time */
#define FLASH_FMA REG(0x400FD000u)
#define FLASH_FMD REG(0x400FD004u)
#define FLASH_FMC REG(0x400FD008u)
#define FLASH_FCRIS REG(0x400FD00Cu)
#define FLASH_FCMISC REG(0x400FD014u)
#define FLASH_FMC_WRKEY 0xA4420000u
#define FLASH_FMC_WRITE 0x1u
#define FLASH_FMC_ERASE 0x2u
#define FLASH_FCRIS_ARIS 0x1u           /* access error: a protected page */

#define CPU_HZ 72000000u     /* paper 3.2: Cortex-M3 at 72 MHz */

#endif
