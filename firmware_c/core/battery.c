#include "battery.h"
#include "airframe_gen.h"
#include <math.h>

static float cell_ocv(float s)
{
    return AIRFRAME_BATTERY_OCV_0 * expf(-AIRFRAME_BATTERY_OCV_1 * s) + AIRFRAME_BATTERY_OCV_2
           + s * (AIRFRAME_BATTERY_OCV_3 + s * (AIRFRAME_BATTERY_OCV_4 + s * AIRFRAME_BATTERY_OCV_5));
}

int battery_remaining_percent(float volts, float amps)
{
    float v_oc, lo = 0.0f, hi = 1.0f;
    int k;
    if (!(volts > 0.0f) || !isfinite(volts)) {
        return -1;
    }
    if (!isfinite(amps)) {
        amps = 0.0f;
    }
    v_oc = volts / AIRFRAME_BATTERY_CELLS + AIRFRAME_BATTERY_CELL_RESISTANCE * amps;
    if (v_oc <= cell_ocv(0.0f)) {
        return 0;
    }
    if (v_oc >= cell_ocv(1.0f)) {
        return 100;
    }
    for (k = 0; k < 20; k++) {      /* bisection on the rising curve: 1e-6 of the charge */
        float mid = 0.5f * (lo + hi);
        if (cell_ocv(mid) < v_oc) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    return (int)(100.0f * 0.5f * (lo + hi) + 0.5f);
}
