/*
 * Flat-array entry points to single core steps, for reference tests through cffi.
 * Parsed by cffi's cdef as well: plain declarations only. Frames ENU/FLU, SI units.
 * Quaternions w x y z; gains/vectors are arrays of 3.
 */
#ifndef CORE_API_H
#define CORE_API_H

/* One estimator tick. q[4], bias[3] are the state, updated in place.
 * params: one value per parameter, in table order (fwc_param_count(); read-only ones are
 * ignored): the estimator takes its gains from them as the vehicle does (fw_params_t.est).
 * q_mocap may be NULL (no mocap this tick). rates_out[3]: bias-corrected rates.
 * initialised: in/out flag of the state. Returns -1, or the index of the first parameter
 * refused (not finite or outside its range: nothing is stepped). */
int fwc_estimator_step(float *q, float *bias, int *initialised, float *mocap_age, const float *params,
                       const float *gyro, const float *accel, const float *q_mocap,
                       float dt, float *rates_out);
/* eq. 6. Writes moments[3], e_r[3], e_w[3]. */
void fwc_att_ctrl(const float *q, const float *w, const float *q_des, const float *w_des,
                  int rate_only, const float *kr, const float *kw,
                  float *moments, float *e_r, float *e_w);
/* Inverse of eq. 2 with saturation. Writes rotor_speed[4]; returns 1 if clipped. */
int fwc_mixer(float thrust, const float *moments, float *rotor_speed);

/* The parameter table (core/params.c, generated from microswarm/onboard.toml): count, name
 * of an index (NULL outside), and its entry: writable flag, default, range (for read-only
 * ones the value itself). */
int fwc_param_count(void);
const char *fwc_param_name(int index);
int fwc_param_info(int index, float *def, float *lo, float *hi);

#endif
