/* The mocap node's per-frame arithmetic: see filters.h.  Every expression is written in the
 * order numpy evaluates its reference (left to right, einsum's pairs), so that rounding is the
 * same; C99 without FMA contraction (-std=c99 sets -ffp-contract=off). */
#define _POSIX_C_SOURCE 199309L             /* clock_gettime */
#include "filters.h"

#include <math.h>
#include <string.h>
#include <time.h>

static int isfin(double x) { return isfinite(x) != 0; }

/* idx checked: every index in 0..n-1 and none twice; mark left zero.  0 or MS_* */
static int check_rows(intptr_t n, intptr_t k, const intptr_t *idx, uint8_t *mark)
{
    intptr_t j;
    int rc = 0;
    for (j = 0; j < k; j++) {
        intptr_t i = idx[j];
        if (i < 0 || i >= n) {
            rc = MS_BAD_INDEX;
            break;
        }
        if (mark[i]) {
            rc = MS_REPEATED;
            break;
        }
        mark[i] = 1;
    }
    for (intptr_t m = 0; m < j; m++)
        mark[idx[m]] = 0;
    return rc;
}

/* one sample of vehicle i (VelocityFilter._update_unique's row) */
static void velocity_row(ms_velocity_state *s, intptr_t i, double tj, const double *zj)
{
    double *t = s->t, *p = s->p, *v = s->v, *P00 = s->P00, *P01 = s->P01, *P11 = s->P11;
    const double *r = s->r, *qa = s->qa;
    if (!(isfin(zj[0]) && isfin(zj[1]) && isfin(zj[2]) && isfin(tj))) {
        s->rejected[i] += 1;
        return;
    }
    if (tj < t[i]) {
        s->late[i] += 1;
        return;
    }
    if (tj == t[i]) {
        s->duplicates[i] += 1;
        return;
    }
    if (s->samples[i] == 0) {                   /* first sample: p = z, v = 0, P = diag(R, vel0_var) */
        for (int a = 0; a < 3; a++) {
            p[3 * i + a] = zj[a];
            v[3 * i + a] = 0.0;
            P00[3 * i + a] = r[a];
            P01[3 * i + a] = 0.0;
            P11[3 * i + a] = s->vel0_var;
        }
    } else {
        const double dt = tj - t[i], dt2 = dt * dt;
        for (int a = 0; a < 3; a++) {
            const intptr_t e = 3 * i + a;
            /* predict: x = F x, P = F P F^T + Q (piecewise white acceleration) */
            const double pp = p[e] + dt * v[e];
            const double p00 = ((P00[e] + 2.0 * dt * P01[e]) + dt2 * P11[e]) + qa[a] * dt2 * dt2 / 4.0;
            const double p01 = (P01[e] + dt * P11[e]) + qa[a] * dt2 * dt / 2.0;
            const double p11 = P11[e] + qa[a] * dt2;
            /* update with H = [1, 0]: K = P H^T / (H P H^T + R), P = (I - K H) P */
            const double S = p00 + r[a];
            const double K0 = p00 / S, K1 = p01 / S;
            const double y = zj[a] - pp;
            p[e] = pp + K0 * y;
            v[e] = v[e] + K1 * y;
            P00[e] = (1.0 - K0) * p00;
            P11[e] = p11 - K1 * p01;
            P01[e] = (1.0 - K0) * p01;
        }
    }
    t[i] = tj;
    s->samples[i] += 1;
}

int ms_velocity_update(ms_velocity_state *s, intptr_t k, const intptr_t *idx, const double *ts, const double *z,
                       uint8_t *mark)
{
    int rc = check_rows(s->n, k, idx, mark);
    if (rc)
        return rc;
    for (intptr_t j = 0; j < k; j++)
        velocity_row(s, idx[j], ts[j], z + 3 * j);
    return 0;
}

/* relative_rotvec of one pair (mocap/velocity.py) */
static void rotvec(const double *q0, const double *q1, double *out)
{
    const double w0 = q0[0], x0 = q0[1], y0 = q0[2], z0 = q0[3];
    const double w1 = q1[0], x1 = q1[1], y1 = q1[2], z1 = q1[3];
    const double w = w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1;       /* q0* q1 = (w, v) */
    const double v0 = w0 * x1 - w1 * x0 - y0 * z1 + z0 * y1;
    const double v1 = w0 * y1 - w1 * y0 - z0 * x1 + x0 * z1;
    const double v2 = w0 * z1 - w1 * z0 - x0 * y1 + y0 * x1;
    const double s = sqrt((v0 * v0 + v2 * v2) + v1 * v1);
    const double angle = 2.0 * atan2(s, fabs(w));                 /* of the quaternion with w >= 0 */
    const double a2 = angle * angle;
    double scale;
    if (angle <= 1e-3)
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0;
    else
        scale = angle / (sin(angle / 2.0) + 0.0);
    scale /= sqrt(w * w + s * s);                                 /* a unit quaternion's v */
    if (w < 0)
        scale *= -1.0;                                            /* -q: the same rotation */
    out[0] = scale * v0;
    out[1] = scale * v1;
    out[2] = scale * v2;
}

void ms_relative_rotvec(intptr_t k, const double *q0, const double *q1, double *out)
{
    for (intptr_t j = 0; j < k; j++)
        rotvec(q0 + 4 * j, q1 + 4 * j, out + 3 * j);
}

/* one attitude of vehicle i (AttitudeRateFilter.update_quat's row) */
static void attitude_row(ms_attitude_state *s, intptr_t i, double tj, const double *qj)
{
    double *quat = s->quat, *omega = s->omega, *P = s->P;
    const double nq = sqrt((qj[0] * qj[0] + qj[2] * qj[2]) + (qj[1] * qj[1] + qj[3] * qj[3]));
    const double q[4] = {qj[0] / nq, qj[1] / nq, qj[2] / nq, qj[3] / nq};
    if (!(isfin(tj) && isfin(q[0]) && isfin(q[1]) && isfin(q[2]) && isfin(q[3])))
        return;
    const double dt = tj - s->t[i];
    if (!(dt > 0)) {
        s->ignored[i] += 1;
        return;
    }
    if (dt <= s->max_dt) {
        double z[3];
        rotvec(quat + 4 * i, q, z);
        const double rz = 2.0 * s->r_att / (dt * dt);
        for (int a = 0; a < 3; a++) {
            const intptr_t e = 3 * i + a;
            const double za = z[a] / dt;
            const int first = !isfin(P[e]);                       /* no rate yet: take the measurement */
            const double prior = first ? 1.0 : P[e] + s->q_alpha * dt;
            const double gain = first ? 1.0 : prior / (prior + rz);
            omega[e] = omega[e] + gain * (za - omega[e]);
            P[e] = first ? rz : (1.0 - gain) * prior;
        }
    }
    memcpy(quat + 4 * i, q, sizeof q);
    s->t[i] = tj;
}

int ms_attitude_update(ms_attitude_state *s, intptr_t k, const intptr_t *idx, const double *ts, const double *q_in,
                       uint8_t *mark)
{
    int rc = check_rows(s->n, k, idx, mark);
    if (rc)
        return rc;
    for (intptr_t j = 0; j < k; j++)
        attitude_row(s, idx[j], ts[j], q_in + 4 * j);
    return 0;
}

intptr_t ms_pose_check(intptr_t k, const double *pos, const double *quat, double *q_out, uint8_t *good)
{
    intptr_t bad = 0;
    for (intptr_t j = 0; j < k; j++) {
        const double *p = pos + 3 * j, *q = quat + 4 * j;
        const double qn = sqrt((q[0] * q[0] + q[2] * q[2]) + (q[1] * q[1] + q[3] * q[3]));
        const int ok = isfin(p[0]) && isfin(p[1]) && isfin(p[2]) && isfin(q[0]) && isfin(q[1])
                       && isfin(q[2]) && isfin(q[3]) && qn > 1e-6;
        good[j] = (uint8_t)ok;
        bad += !ok;
        for (int c = 0; c < 4; c++)
            q_out[4 * j + c] = q[c] / qn;
    }
    return bad;
}

intptr_t ms_wire_poses(intptr_t m, const intptr_t *known, const uint8_t *wire_pos, const uint8_t *wire_quat,
                       double *pos, double *quat, uint8_t *good)
{
    static const int wxyz[4] = {3, 0, 1, 2};                      /* the wire's qx qy qz qw as w x y z */
    intptr_t bad = 0;
    for (intptr_t j = 0; j < m; j++) {
        float f[7];
        memcpy(f, wire_pos + 12 * known[j], 12);
        memcpy(f + 3, wire_quat + 16 * known[j], 16);
        double *p = pos + 3 * j, *q = quat + 4 * j;
        for (int c = 0; c < 3; c++)
            p[c] = (double)f[c];
        for (int c = 0; c < 4; c++)
            q[c] = (double)f[3 + wxyz[c]];
        const double qn = sqrt((q[0] * q[0] + q[2] * q[2]) + (q[1] * q[1] + q[3] * q[3]));
        const int ok = isfin(p[0]) && isfin(p[1]) && isfin(p[2]) && isfin(qn) && qn >= 1e-6;
        good[j] = (uint8_t)ok;
        bad += !ok;
        for (int c = 0; c < 4; c++)
            q[c] /= qn;
    }
    return bad;
}

intptr_t ms_frame_every(ms_velocity_state *vs, ms_attitude_state *as, double t_sample, const double *pos,
                        const double *quat, double *q_out, uint8_t *good, double *raw, double *quat_store,
                        double *last_seen, double *bus_rows, uint64_t *bus_seq)
{
    const intptr_t n = vs->n;
    const intptr_t bad = ms_pose_check(n, pos, quat, q_out, good);
    if (as->n != n)
        return MS_BAD_INDEX;
    if (bad)
        return bad;
    for (intptr_t i = 0; i < n; i++)
        velocity_row(vs, i, t_sample, pos + 3 * i);
    for (intptr_t i = 0; i < n; i++)
        attitude_row(as, i, t_sample, q_out + 4 * i);
    memcpy(raw, pos, (size_t)n * 3 * sizeof *raw);
    memcpy(quat_store, q_out, (size_t)n * 4 * sizeof *quat_store);
    for (intptr_t i = 0; i < n; i++)
        last_seen[i] = t_sample;
    if (bus_seq != NULL) {                            /* the sequence locks' write side: odd, then the */
        for (intptr_t i = 0; i < n; i++)              /* slots' stores after it (release) */
            __atomic_store_n(&bus_seq[i], bus_seq[i] + 1, __ATOMIC_RELAXED);
        __atomic_thread_fence(__ATOMIC_RELEASE);
    }
    for (intptr_t i = 0; i < n; i++) {                /* PoseBus slots: t_sample raw quat pos vel flags t_pub */
        double *row = bus_rows + 16 * i;
        row[0] = t_sample;
        memcpy(row + 1, pos + 3 * i, 3 * sizeof *row);
        memcpy(row + 4, q_out + 4 * i, 4 * sizeof *row);
        memcpy(row + 8, vs->p + 3 * i, 3 * sizeof *row);
        memcpy(row + 11, vs->v + 3 * i, 3 * sizeof *row);
        row[14] = 1.0;                                /* VALID */
    }
    struct timespec now;
    clock_gettime(CLOCK_MONOTONIC, &now);
    const double t_pub = (double)now.tv_sec + (double)now.tv_nsec * 1e-9;
    for (intptr_t i = 0; i < n; i++)
        bus_rows[16 * i + 15] = t_pub;
    if (bus_seq != NULL)                              /* even: the slots' stores before it (release) */
        for (intptr_t i = 0; i < n; i++)
            __atomic_store_n(&bus_seq[i], bus_seq[i] + 1, __ATOMIC_RELEASE);
    return 0;
}
