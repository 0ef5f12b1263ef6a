/*
 * Mahony filter (Mahony, Hamel, Pflimlin 2008, "explicit complementary filter"):
 *   v_hat = R^T a3            predicted direction of the specific force at rest
 *   e     = a_meas/|a| x v_hat, weighted by the accel gate
 *   w     = gyro - b + kp e
 *   b    <- b - ki e dt
 *   q    <- q (x) exp(w dt)   (exact exponential, then normalised)
 * The gate: weight 1 - | |a| - g | / (acc_gate g), clamped to [0, 1], so the correction
 * fades out while the vehicle accelerates (a flip, a hard climb) instead of tilting the
 * estimate towards a specific force that is not gravity.
 * Mocap yaw: the twist about world z of q_mocap (x) q^-1 is removed (fraction k_yaw)
 * by rotating the estimate about world z only.
 * Mocap tilt: then the estimate's b3 (in the world) is turned towards the mocap's b3
 * by the fraction k_tilt of the angle between them, about their common normal, so
 * yaw is untouched.  While mocap is fresh the accel weight is scaled by acc_mocap:
 * in flight the accelerometer measures the thrust direction (u1 b3 / m plus drag),
 * which the Mahony correction would take for gravity and pull a held tilt to level.
 *
 * Edge cases: |a| = 0 or not finite gives weight 0 (no division); a non-finite gyro
 * sample is skipped so one bad sample cannot poison q or b.
 */
#include "estimator.h"
#include "airframe_gen.h"
#include <math.h>

#define EST_PI 3.14159265f

void estimator_init(estimator_t *self)
{
    self->q = q_identity();
    self->bias = v3(0.0f, 0.0f, 0.0f);
    self->initialised = 0;
    self->mocap_age = 1e9f;
}

/* Accelerometer weight for a reading of norm n: 1 at |n| = g, falling to 0 at
 * |n - g| = gate g (in flight the reading is thrust/m, not gravity). */
static float accel_weight_of_norm(float n, float gate)
{
    float w;
    if (!isfinite(n) || !(gate > 0.0f)) {
        return 0.0f;
    }
    w = 1.0f - fabsf(n - AIRFRAME_GRAVITY) / (gate * AIRFRAME_GRAVITY);
    return w > 0.0f ? (w < 1.0f ? w : 1.0f) : 0.0f;
}

/* Smallest rotation taking the measured up direction (body) onto world a3: the level
 * attitude with zero yaw. Upside down (a . a3 = -1) it picks 180 deg about b1. */
static quat_t level_from_accel(vec3_t a)
{
    vec3_t u = v3_scale(a, 1.0f / v3_norm(a));
    vec3_t axis = v3_cross(u, v3(0.0f, 0.0f, 1.0f));
    quat_t q;
    q.w = 1.0f + u.z;
    q.x = axis.x; q.y = axis.y; q.z = axis.z;
    if (q.w < 1e-6f) {
        q.w = 0.0f; q.x = 1.0f; q.y = 0.0f; q.z = 0.0f;
    }
    return q_normalize(q);
}

static float wrap_pi(float a)
{
    while (a > EST_PI) { a -= 2.0f * EST_PI; }
    while (a < -EST_PI) { a += 2.0f * EST_PI; }
    return a;
}

void estimator_step(estimator_t *self, const estimator_in_t *in, estimator_out_t *out)
{
    const estimator_gains_t *g = &in->gains;
    float a_norm = v3_norm(in->accel);
    float wa = accel_weight_of_norm(a_norm, g->acc_gate);
    vec3_t e = v3(0.0f, 0.0f, 0.0f);
    if (self->mocap_age < EST_MOCAP_FRESH_S) {
        wa *= g->acc_mocap;
    }
    vec3_t w;

    if (!self->initialised && wa > 0.5f) {
        self->q = level_from_accel(in->accel);
        self->initialised = 1;
    }
    if (wa > 0.0f) {
        vec3_t a_hat = v3_scale(in->accel, 1.0f / a_norm);
        vec3_t v_hat = q_rotate_inv(self->q, v3(0.0f, 0.0f, 1.0f));
        e = v3_scale(v3_cross(a_hat, v_hat), wa);
    }
    if (v3_finite(in->gyro)) {
        self->bias = v3_sub(self->bias, v3_scale(e, g->ki * in->dt));
        out->rates = v3_sub(in->gyro, self->bias);
        w = v3_add(out->rates, v3_scale(e, g->kp));
        self->q = q_normalize(q_mul(self->q, q_from_rotvec(v3_scale(w, in->dt))));
    } else {
        out->rates = v3(0.0f, 0.0f, 0.0f);
    }

    if (in->has_mocap && q_finite(in->q_mocap)) {
        /* twist about world z of the error rotation q_err = q_mocap (x) q^-1 */
        quat_t q_moc = q_normalize(in->q_mocap);
        quat_t q_err = q_mul(q_moc, q_conj(self->q));
        float yaw_err = wrap_pi(2.0f * atan2f(q_err.z, q_err.w));
        vec3_t e_b = q_rotate_inv(self->q, v3(0.0f, 0.0f, yaw_err));
        vec3_t b3_est, b3_moc, axis;
        float s, c;
        self->q = q_normalize(q_mul(q_about_z(g->k_yaw * yaw_err), self->q));
        self->bias = v3_sub(self->bias, v3_scale(e_b, g->ki_yaw));
        b3_est = q_rotate(self->q, v3(0.0f, 0.0f, 1.0f));
        b3_moc = q_rotate(q_moc, v3(0.0f, 0.0f, 1.0f));
        axis = v3_cross(b3_est, b3_moc);              /* |axis| = sin(angle) */
        s = v3_norm(axis);
        c = v3_dot(b3_est, b3_moc);
        if (s > 1e-7f) {
            float angle = atan2f(s, c);
            self->q = q_normalize(q_mul(q_from_rotvec(v3_scale(axis, g->k_tilt * angle / s)), self->q));
        }
        self->mocap_age = 0.0f;
    } else if (self->mocap_age < 1e9f) {
        self->mocap_age += in->dt;
    }
    out->q = self->q;
    out->accel_weight = wa;
}
