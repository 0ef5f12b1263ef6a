/*
 * qemu bench: instructions per 600 Hz tick on a Cortex-M3.
 *   qemu-system-arm -M lm3s6965evb -nographic -semihosting -icount shift=0 -kernel bench.elf
 * With -icount shift=0 virtual time advances 1 ns per instruction, and SysTick counts
 * virtual time. The SysTick-counts-per-instruction ratio is calibrated on a loop of
 * known length (subs + bne = 2 instructions per turn), then the tick loop is timed.
 */
#include <stdio.h>
#include <stdint.h>
#include "cm3_regs.h"
#include "bench_tick.h"

#define BENCH_TICKS 600u
#define CAL_TURNS 200000u

void SysTick_Handler(void) {}

static void spin(uint32_t n)
{
    __asm volatile("1: subs %0, %0, #1\n\tbne 1b" : "+r"(n));
}

static uint32_t elapsed(uint32_t start, uint32_t end)   /* down-counter, 24 bits */
{
    return (start - end) & 0x00FFFFFFu;
}

int main(void)
{
    static bench_t b;
    uint32_t t0, t1, cal, run, i;
    double per_instr, instr_per_tick;

    SYST_RVR = 0x00FFFFFFu;
    SYST_CVR = 0u;
    SYST_CSR = SYST_CSR_CLKSOURCE | SYST_CSR_ENABLE;   /* no interrupt: read only */

    t0 = SYST_CVR; spin(CAL_TURNS); t1 = SYST_CVR;
    cal = elapsed(t0, t1);
    per_instr = (double)cal / (2.0 * CAL_TURNS);

    bench_init(&b);
    t0 = SYST_CVR;
    for (i = 0; i < BENCH_TICKS; i++) {
        bench_tick(&b);
    }
    t1 = SYST_CVR;
    run = elapsed(t0, t1);
    instr_per_tick = (double)run / per_instr / BENCH_TICKS;
    printf("calibration: %lu systick counts for %lu instructions\n",
           (unsigned long)cal, (unsigned long)(2u * CAL_TURNS));
    printf("ticks %lu state %d systick %lu\n", (unsigned long)BENCH_TICKS, (int)b.v.fs.state,
           (unsigned long)run);
    printf("CM3_INSTR_PER_TICK %.0f\n", instr_per_tick);
    return 0;
}
