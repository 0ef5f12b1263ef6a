/* SysTick HAL: the periodic interrupt that paces the onboard loop. */
#ifndef SYSTICK_H
#define SYSTICK_H
#include <stdint.h>

/* SysTick_Handler fires rate_hz times per second (CPU_HZ must be a multiple). */
void systick_init(uint32_t rate_hz);

#endif
