/* The group node's references sampled (bridge/control/reference.py, ReferenceBatch.sample) for
 * m piecewise-polynomial trajectories in one call: its numpy reference's steps (segment search,
 * local time, the powers of tau and their sum with each derivative's coefficients), the powers
 * as products and the sums in order (numpy takes pow and einsum's order: the two agree to
 * rounding).  Arrays are
 * C-contiguous float64 / int64 (numpy row-major). */
#ifndef MS_REFERENCE_H
#define MS_REFERENCE_H

#include <stdint.h>

/* Trajectory r < m: S segments (padded), breaks[r][0..S] (padding: its last break repeated),
 * nseg[r] >= 1 real segments, table[r][s][k][d][c] (S, 5, D1, 4) derivative k (position .. snap)
 * of column c (x, y, z, yaw), coefficient d of tau^(D1-1-d).  At flight time t: its segment
 * seg = min(#{interior breaks <= t}, nseg - 1), tau = t - breaks[seg] clamped at 0 (past its end:
 * the segment's length), the derivatives zero before its start and past its end (it holds).
 * Writes out[row][k][c] (5, 4) of row = dest[r] (dest NULL: r). */
void ms_reference_sample(int m, int S, int D1, const double *table, const double *breaks,
                         const int64_t *nseg, double t, const int64_t *dest, double *out);

#endif
