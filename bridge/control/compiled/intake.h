/*
 * A group node's poses of one tick, taken from the pose bus in one call
 * (bridge/daemon/group_node.py: GroupNode._poses; its numpy path is the reference).
 *
 * The bus (mocap/pose_bus.py) holds per vehicle a uint64 sequence lock in seq[] and a slot
 * of MS_BUS_SLOT doubles in data[]: t_sample, raw[3], quat[4] (w x y z), pos[3], vel[3],
 * flags (bit 0 valid), t_pub.  A slot is read as the bus's readers read it: the counter,
 * the slot, the counter again; a slot being written (odd counter, or changed meanwhile) is
 * left alone and flagged in torn[] (the caller reads it again the slow way).
 */
#ifndef MS_INTAKE_H
#define MS_INTAKE_H

#include <stdint.h>

enum { MS_BUS_SLOT = 16, MS_BUS_VALID = 1, MS_SAMPLE = 8 };

/* Rows 0..n-1 are the bus's slots slot0..slot0+n-1.  Row i is fresh when its slot is valid
 * and sampled after seen[i] (NaN t_sample: never); for a fresh row: fresh[i] = 1,
 * pos[i] = the slot's pos + (t - t_sample) * vel (predicted to t, as the numpy path),
 * vel[i], R[i] (3x3, row-major) from its quaternion (ms_matrix_from_quat), seen[i] = t_sample,
 * pub[i] = t_pub, sample[i] = (t_sample, raw, quat) (MS_SAMPLE doubles).  Other rows are
 * left as they were (fresh[i] = 0).  Returns the count of fresh rows. */
int ms_take_poses(int n, const double *data, const uint64_t *seq, int slot0, double t, double *seen,
                  double *pos, double *vel, double *R, double *pub, double *sample, uint8_t *fresh,
                  uint8_t *torn);

#endif
