/* The mocap node's per-frame arithmetic (mocap/velocity.py, mocap/node.py, mocap/sources.py)
 * for the k rows of a frame in one call each.
 *
 * Each is its numpy reference compiled, operation for operation and in numpy's order
 * (einsum's sum of four squares is (a0^2 + a2^2) + (a1^2 + a3^2), of three (a0^2 + a2^2) + a1^2),
 * so that results are equal bit for bit with the same libm (tests/test_mocap_compiled.py
 * checks them against the references).  Arrays are C-contiguous (numpy row-major): vectors
 * (k, 3), quaternions (k, 4) [w, x, y, z]; vehicle indices idx (k,) intptr_t, 0..n-1.
 * A function given an index out of range or a vehicle twice changes nothing and returns
 * MS_BAD_INDEX / MS_REPEATED (the binding then runs the numpy reference, whatever it does). */
#ifndef MS_MOCAP_FILTERS_H
#define MS_MOCAP_FILTERS_H

#include <stdint.h>

#define MS_BAD_INDEX (-1)
#define MS_REPEATED (-2)

/* A velocity filter of n vehicles (VelocityFilter): position and acceleration noise variances
 * r, qa (3,), vel0_var; state t, p, v, P00, P01, P11 (n, 3 each but t), samples, late,
 * duplicates, rejected (n,).  The binding points these at the filter's own arrays. */
typedef struct {
    intptr_t n;
    const double *r, *qa;
    double vel0_var;
    double *t, *p, *v, *P00, *P01, *P11;
    int64_t *samples, *late, *duplicates, *rejected;
} ms_velocity_state;

/* An attitude-rate filter of n vehicles (AttitudeRateFilter): attitude noise variance r_att
 * [rad^2], angular acceleration noise variance q_alpha, max_dt [s]; state t (n,), quat (n, 4),
 * omega, P (n, 3), ignored (n,). */
typedef struct {
    intptr_t n;
    double r_att, q_alpha, max_dt;
    double *t, *quat, *omega, *P;
    int64_t *ignored;
} ms_attitude_state;

/* VelocityFilter._update_unique: samples z (k, 3) [m] at ts (k,) [s] of vehicles idx.  A row
 * with a non-finite sample counts in rejected, one older than its filter in late, one at its
 * filter's time in duplicates; a vehicle's first sample sets p = z, v = 0, P = diag(r, vel0_var);
 * the others are one predict + update of the constant-velocity Kalman filter per axis.
 * mark (n,) scratch, zero on entry and on return.  Returns 0, MS_BAD_INDEX or MS_REPEATED. */
int ms_velocity_update(ms_velocity_state *s, intptr_t k, const intptr_t *idx, const double *ts, const double *z,
                       uint8_t *mark);

/* AttitudeRateFilter.update_quat: attitudes q_in (k, 4) (normalised here) at ts (k,) [s] of
 * vehicles idx.  A finite sample not newer than its vehicle's last counts in ignored; one newer
 * by at most max_dt [s] updates the rate's scalar Kalman filter per body axis with the
 * measurement log(R_prev^T R) / dt; every newer one becomes the vehicle's last attitude.
 * mark as above.  Returns 0, MS_BAD_INDEX or MS_REPEATED. */
int ms_attitude_update(ms_attitude_state *s, intptr_t k, const intptr_t *idx, const double *ts, const double *q_in,
                       uint8_t *mark);

/* MocapNode.tick's usual frame, every vehicle 0..n-1 in row order at one t_sample: the rows
 * checked (ms_pose_check, q_out and good); when every one is good, the velocity filter's and
 * the attitude-rate filter's updates of every row (q_out: as the node hands them on), raw =
 * pos, quat = q_out, last_seen = t_sample (n,), and the pose bus's slots of the frame in
 * bus_rows (n, 16; mocap/pose_bus.py's layout, flags valid, t_pub CLOCK_MONOTONIC [s] as
 * Python's time.monotonic, taken last).  bus_seq: NULL, or the pose bus's sequence locks (n,)
 * when bus_rows is the bus's own block: then the slots are written under them as PoseBus.publish_rows
 * does (every lock odd, the slots, every lock even).  Returns the rows not good (then nothing but
 * q_out and good is written), or MS_BAD_INDEX when the filters are not both of n vehicles. */
intptr_t ms_frame_every(ms_velocity_state *vs, ms_attitude_state *as, double t_sample, const double *pos,
                        const double *quat, double *q_out, uint8_t *good, double *raw, double *quat_store,
                        double *last_seen, double *bus_rows, uint64_t *bus_seq);

/* relative_rotvec: rotation vectors out (k, 3) [rad] from unit attitudes q0 to q1 (k, 4). */
void ms_relative_rotvec(intptr_t k, const double *q0, const double *q1, double *out);

/* MocapNode._check's test of a frame's rows: good[j] = 1 when pos[j] and quat[j] are finite and
 * |quat[j]| > 1e-6, then q_out[j] = quat[j] / |quat[j]| (every row).  Returns the rows not good. */
intptr_t ms_pose_check(intptr_t k, const double *pos, const double *quat, double *q_out, uint8_t *good);

/* ClientStream._poses: the wire's float32 x y z (bodies, 3) and qx qy qz qw (bodies, 4) at
 * wire_pos, wire_quat (little-endian, any alignment), bodies known[j] (m of them) taken in
 * turn: pos (m, 3) and quat (m, 4) [w, x, y, z] as float64, quat / |quat|, good[j] = 1 when
 * the position and |quat| are finite and |quat| >= 1e-6.  Returns the rows not good. */
intptr_t ms_wire_poses(intptr_t m, const intptr_t *known, const uint8_t *wire_pos, const uint8_t *wire_quat,
                       double *pos, double *quat, uint8_t *good);

#endif
