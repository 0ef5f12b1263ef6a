#include "systick.h"
#include "cm3_regs.h"

void systick_init(uint32_t rate_hz)
{
    SYST_RVR = CPU_HZ / rate_hz - 1u;     /* 119,999 at 600 Hz */
    SYST_CVR = 0u;
    SYST_CSR = SYST_CSR_CLKSOURCE | SYST_CSR_TICKINT | SYST_CSR_ENABLE;
}
