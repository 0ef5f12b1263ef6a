/* See reference.h; the numpy reference is ReferenceBatch.sample with compiled=False
 * (bridge/control/reference.py) and trajectory.evaluate_table / local_time. */
#include "reference.h"

#include <stddef.h>

enum { N_DERIV = 5, COLUMNS = 4, MAX_D1 = 64 };

void ms_reference_sample(int m, int S, int D1, const double *table, const double *breaks,
                         const int64_t *nseg, double t, const int64_t *dest, double *out)
{
    const size_t seg_size = (size_t)N_DERIV * (size_t)D1 * COLUMNS;
    double pw[MAX_D1];
    int r;
    if (D1 > MAX_D1) {
        return;                   /* the binding refuses it first */
    }
    for (r = 0; r < m; r++) {
        const double *b = breaks + (size_t)r * (size_t)(S + 1);
        const int64_t last = nseg[r] - 1;
        double *o = out + (size_t)(dest != NULL ? dest[r] : r) * N_DERIV * COLUMNS;
        const double *tab;
        double start, tau, moving, x;
        int64_t seg = 0;
        int j, k, d, c;
        for (j = 1; j < S; j++) {          /* (interior <= t).sum() */
            seg += b[j] <= t;
        }
        if (seg > last) {
            seg = last;
        }
        start = b[seg];
        /* local_time: past the end, the segment's length; else t - start, not below 0 */
        if (t > b[nseg[r]]) {
            tau = b[seg + 1] - start;
            moving = 0.0;
        } else {
            x = t - start;
            tau = x >= 0.0 ? x : 0.0;
            moving = t < start ? 0.0 : 1.0;
        }
        /* tau^(D1-1-d) by products (numpy's pow: a few ulp apart, not libm's cost) */
        pw[D1 - 1] = 1.0;
        for (d = D1 - 2; d >= 0; d--) {
            pw[d] = pw[d + 1] * tau;
        }
        tab = table + ((size_t)r * (size_t)S + (size_t)seg) * seg_size;
        for (k = 0; k < N_DERIV; k++) {
            for (c = 0; c < COLUMNS; c++) {
                const double *col = tab + (size_t)k * (size_t)D1 * COLUMNS + c;
                double sum = col[0] * pw[0];
                for (d = 1; d < D1; d++) {
                    sum += col[(size_t)d * COLUMNS] * pw[d];
                }
                o[k * COLUMNS + c] = k ? sum * moving : sum;
            }
        }
    }
}
