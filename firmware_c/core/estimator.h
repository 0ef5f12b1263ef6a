/*
 * Attitude estimator: Mahony complementary filter on SO(3) (quaternion form) with a
 * gyro-bias integral, from gyro and accelerometer, corrected by mocap attitude when it
 * arrives: yaw always, tilt too (fraction k_tilt per sample).
 *
 * Departures from the paper: the paper only says that "the onboard rate gyros and
 * accelerometer are used to estimate the orientation and angular velocity" (3.3);
 * the filter, the accelerometer gate and the mocap yaw correction are ours.
 */
#ifndef ESTIMATOR_H
#define ESTIMATOR_H
#include "fw_math.h"

typedef struct {
    float kp;          /* [rad/s] proportional gain of the gravity-direction correction */
    float ki;          /* [rad/s^2] integral gain (gyro-bias estimate) */
    float acc_gate;    /* relative |a| error at which the accel weight reaches zero */
    float k_yaw;       /* fraction of the mocap yaw error removed per mocap sample, 0..1 */
    float ki_yaw;      /* [1/s] bias-integral gain of the mocap yaw error, per sample */
    float k_tilt;      /* fraction of the mocap tilt error removed per mocap sample, 0..1 */
    float acc_mocap;   /* factor on the accel weight while mocap is fresh, 0..1 */
} estimator_gains_t;

/* mocap attitude younger than this counts as fresh: in flight the accelerometer reads
 * the thrust direction, not gravity, so with mocap at hand it is trusted less */
#define EST_MOCAP_FRESH_S 0.5f

typedef struct {
    quat_t q;          /* body FLU -> world ENU */
    vec3_t bias;       /* [rad/s] gyro bias estimate */
    int initialised;   /* 0 until the first usable accel sample levelled the estimate */
    float mocap_age;   /* [s] since the last mocap attitude */
} estimator_t;

typedef struct {
    vec3_t gyro;       /* [rad/s] body FLU */
    vec3_t accel;      /* [m/s^2] specific force, body FLU (+g along b3 at rest) */
    int has_mocap;     /* a mocap attitude arrived since the last tick */
    quat_t q_mocap;    /* mocap attitude, body FLU -> world ENU */
    float dt;          /* [s] */
    estimator_gains_t gains;
} estimator_in_t;

typedef struct {
    quat_t q;          /* attitude estimate */
    vec3_t rates;      /* [rad/s] bias-corrected body rates */
    float accel_weight;/* 0..1, weight the accelerometer got this tick */
} estimator_out_t;

void estimator_init(estimator_t *self);
void estimator_step(estimator_t *self, const estimator_in_t *in, estimator_out_t *out);

#endif
