/* A steady hover's tick, quiet or not (quiet.h). */
#include <stddef.h>

#include "quiet.h"

int ms_supervision_quiet(int n, double t, const double *unseen, const int64_t *fw_code,
                         const uint8_t *fw_alarm, int fw_codes, const double *last_frame,
                         int link_grace, const int64_t *battery, int battery_limit, const double *pos,
                         const intptr_t *phase, const uint8_t *flying, int phases,
                         const double *floor_z, const double *walls, const double *limit)
{
    int i, c;
    for (i = 0; i < n; i++) {
        const double *p = pos + 3 * (size_t)i;
        if (fw_code[i] < 0 || fw_code[i] >= fw_codes || fw_alarm[fw_code[i]]) {
            return 0;
        }
        if (link_grace && !(t - last_frame[i] <= limit[MS_QUIET_LINK_LOST])) {
            return 0;
        }
        if (unseen[i] > limit[MS_QUIET_MOCAP_FAILSAFE] || unseen[i] > limit[MS_QUIET_MOCAP_DISARM]) {
            return 0;
        }
        if (phase[i] < 0 || phase[i] >= phases) {
            return 0;
        }
        if (flying[phase[i]] && p[2] < floor_z[i] + limit[MS_QUIET_ON_GROUND_Z]) {
            return 0;
        }
        for (c = 0; c < 3; c++) {
            if (p[c] < walls[c] || p[c] > walls[3 + c]) {
                return 0;
            }
        }
        if (battery_limit > 0 && (uint64_t)battery[i] <= (uint64_t)battery_limit) {
            return 0;
        }
    }
    return 1;
}
