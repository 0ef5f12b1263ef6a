/* See intake.h. */
#include "intake.h"
#include "position.h"

#include <string.h>

int ms_take_poses(int n, const double *data, const uint64_t *seq, int slot0, double t, double *seen,
                  double *pos, double *vel, double *R, double *pub, double *sample, uint8_t *fresh,
                  uint8_t *torn)
{
    int count = 0;
    for (int i = 0; i < n; ++i) {
        const int s = slot0 + i;
        double slot[MS_BUS_SLOT];
        /* the sequence lock's read side: acquire loads keep the slot's loads between the two
         * counter loads (the writer makes the counter odd, writes, makes it even) */
        const uint64_t s1 = __atomic_load_n(&seq[s], __ATOMIC_ACQUIRE);
        memcpy(slot, data + (int64_t)s * MS_BUS_SLOT, sizeof slot);
        __atomic_thread_fence(__ATOMIC_ACQUIRE);
        const uint64_t s2 = __atomic_load_n(&seq[s], __ATOMIC_RELAXED);
        fresh[i] = 0;
        torn[i] = (uint8_t)(s1 != s2 || (s1 & 1u));
        if (torn[i])
            continue;
        const double t_sample = slot[0];
        const double flags = slot[14];              /* small whole numbers; NaN in a slot never written */
        const int valid = flags >= 0.0 && flags < 256.0 && ((int)flags & MS_BUS_VALID) != 0;
        if (!valid || !(t_sample > seen[i]))
            continue;
        const double dt = t - t_sample;
        for (int k = 0; k < 3; ++k) {
            pos[3 * i + k] = slot[8 + k] + dt * slot[11 + k];
            vel[3 * i + k] = slot[11 + k];
        }
        ms_matrix_from_quat(1, slot + 4, R + 9 * i);
        seen[i] = t_sample;
        pub[i] = slot[15];
        memcpy(sample + MS_SAMPLE * i, slot, MS_SAMPLE * sizeof(double));
        fresh[i] = 1;
        ++count;
    }
    return count;
}
