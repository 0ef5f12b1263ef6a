/* Flash HAL: erase a 1 KiB page, program a 32-bit word (NOR: bits only go 1 -> 0). */
#ifndef FLASH_H
#define FLASH_H
#include <stdint.h>

#define FLASH_PAGE_BYTES 1024u   /* the LM3S6965's erase unit */

void flash_init(void);
int flash_erase(uint32_t page_addr);          /* 0 on success, -1 on an access error */
int flash_program(uint32_t addr, uint32_t word);
const volatile uint32_t *flash_read(uint32_t addr);

#endif
