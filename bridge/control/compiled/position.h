/* The group node's position controller (bridge/control/position.py: paper eq. 5 with the
 * Mellinger & Kumar flatness feed-forward) for n vehicles in one call.
 *
 * It is the numpy reference (position.reference_update) compiled, operation for operation,
 * NaN for NaN: numpy's maximum/clip propagate a NaN, so do these (comparisons, not fmin/fmax);
 * a NaN F_des is not "ok" (b3_des = a3); a NaN u1 counts as saturated.  Arrays are C-contiguous
 * float64 (numpy row-major): vectors (n, 3), matrices (n, 3, 3) body-to-world, R[i][r][c]. */
#ifndef MS_POSITION_H
#define MS_POSITION_H

#include <stdint.h>

/* One control tick of n vehicles.  In: pos, vel (n, 3) world ENU; R (n, 3, 3) measured
 * attitude; the reference ref_pos, ref_vel, ref_acc, ref_jerk (n, 3), yaw, yaw_rate (n);
 * per-row gains kp, kv, ki (n, 3), the integral's bound i_max (n, 3) and whether it grows i_on
 * (n, 3, 0 or 1), tan_max_tilt (n); mass [kg], g [m/s^2], max_thrust [N], dt [s]; drag non-zero
 * feeds the drag at v_T forward with drag_linear and drag_rotor [N s/m].  integral (n, 3) [m s]
 * is updated in place.  Out: quat (n, 4) [w, x, y, z] (w >= 0), thrust (n,) u1 / max_thrust,
 * body_rates (n, 3), R_des (n, 3, 3), saturated (n,) 0 or 1. */
void ms_position_update(int n, const double *pos, const double *vel, const double *R,
                        const double *ref_pos, const double *ref_vel, const double *ref_acc,
                        const double *ref_jerk, const double *yaw, const double *yaw_rate,
                        const double *kp, const double *kv, const double *ki, const double *i_max,
                        const uint8_t *i_on, const double *tan_max_tilt, double mass, double g,
                        double max_thrust, double dt, int drag, double drag_linear, double drag_rotor,
                        double *integral, double *quat, double *thrust, double *body_rates,
                        double *R_des, uint8_t *saturated);

/* The layout of a reference row (microswarm.trajectory.FlatState.table: derivative k of
 * (x, y, z, yaw) at ref[MS_REF_STRIDE * i + 4 k + c]). */
enum {
    MS_REF_STRIDE = 20,           /* N_DERIV (5) x 4 doubles a vehicle */
    MS_REF_POS = 0, MS_REF_VEL = 4, MS_REF_ACC = 8, MS_REF_JERK = 12,
    MS_REF_YAW = 3, MS_REF_YAW_RATE = 7
};

/* GroupNode._control's compiled part: ms_position_update with the reference as its table
 * ref (n, 5, 4) (above), then per vehicle whether its command is finite (finite[i] 0 or 1:
 * the sum of its quat, rates and thrust is) and the host failsafe attitude
 * (bridge/control/failsafe.py, failsafe_attitude) where level[i] is non-zero or the command
 * is not finite: quat level at the heading of R[i] ([cos psi/2, 0, 0, sin psi/2], psi =
 * atan2(R[i][1][0], R[i][0][0])), zero body rates, thrust failsafe_thrust where descend[i]
 * is non-zero, else 0.  R_des and saturated stay the controller's. */
void ms_control_update(int n, const double *pos, const double *vel, const double *R, const double *ref,
                       const double *kp, const double *kv, const double *ki, const double *i_max,
                       const uint8_t *i_on, const double *tan_max_tilt, double mass, double g,
                       double max_thrust, double dt, int drag, double drag_linear, double drag_rotor,
                       const uint8_t *level, const uint8_t *descend, double failsafe_thrust,
                       double *integral, double *quat, double *thrust, double *body_rates,
                       double *R_des, uint8_t *saturated, uint8_t *finite);

/* Quaternions q (n, 4) [w, x, y, z], normalised here, to rotation matrices R (n, 3, 3)
 * (microswarm/rotations.matrix_from_quat). */
void ms_matrix_from_quat(int n, const double *q, double *R);

/* Rotation matrices R (n, 3, 3) to unit quaternions q (n, 4), w >= 0, by Shepperd's method
 * (microswarm/rotations.quat_from_matrix: the first of equal largest pivots). */
void ms_quat_from_matrix(int n, const double *R, double *q);

#endif
