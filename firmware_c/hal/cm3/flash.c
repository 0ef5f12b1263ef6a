/* The LM3S6965 flash controller (datasheet 8.2.2): polled erase and program. */
#include "flash.h"
#include "cm3_regs.h"

void flash_init(void)
{
    SYSCTL_USECRL = CPU_HZ / 1000000u - 1u;   /* program/erase timing from the CPU clock */
}

static int run(uint32_t addr, uint32_t command)
{
    FLASH_FCMISC = FLASH_FCRIS_ARIS;          /* clear an earlier access error */
    FLASH_FMA = addr;
    FLASH_FMC = FLASH_FMC_WRKEY | command;
    while (FLASH_FMC & command) {
    }
    return (FLASH_FCRIS & FLASH_FCRIS_ARIS) ? -1 : 0;
}

int flash_erase(uint32_t page_addr)
{
    return run(page_addr & ~(FLASH_PAGE_BYTES - 1u), FLASH_FMC_ERASE);
}

int flash_program(uint32_t addr, uint32_t word)
{
    FLASH_FMD = word;
    return run(addr, FLASH_FMC_WRITE);
}

const volatile uint32_t *flash_read(uint32_t addr)
{
    return (const volatile uint32_t *)addr;
}
