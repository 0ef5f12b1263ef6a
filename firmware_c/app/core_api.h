/*
 * Flat-array entry points to single core steps, for reference tests through cffi.
 * Parsed by cffi's cdef as well: plain declarations only. Frames ENU/FLU, SI units.
 * Quaternions w x y z; gains/vectors are arrays of 3.
 */
#ifndef CORE_API_H
#define CORE_API_H

/* One estimator tick. q[4], bias[3] are the state, updated in place.
 * gains: kp, ki, acc_gate, k_yaw, ki_yaw. q_mocap may be NULL (no mocap this tick).
 * rates_out[3]: bias-corrected rates. initialised: in/out flag of the state. */
void fwc_estimator_step(float *q, float *bias, int *initialised, float *mocap_age, const float *gains,
                        const float *gyro, const float *accel, const float *q_mocap,
                        float dt, float *rates_out);
/* eq. 6. Writes moments[3], e_r[3], e_w[3]. */
void fwc_att_ctrl(const float *q, const float *w, const float *q_des, const float *w_des,
                  int rate_only, const float *kr, const float *kw,
                  float *moments, float *e_r, float *e_w);
/* Inverse of eq. 2 with saturation. Writes rotor_speed[4]; returns 1 if clipped. */
int fwc_mixer(float thrust, const float *moments, float *rotor_speed);

#endif
