/* See position.h.  The equations and the departures from the paper are documented once, in
 * bridge/control/position.py (module docstring); this file follows its numpy reference step by
 * step, in the same order of operations, so that the two agree to rounding (here: to the bit).
 *
 * NaN rules of numpy kept here (a row whose input is not finite must give numpy's outputs,
 * NaN for NaN, and leave the other rows alone):
 * - np.maximum(a, b), np.clip(a, lo, hi) return a NaN operand (max_nan, clip_nan; C's fmax and
 *   fmin would drop it);
 * - np.argmax returns the first NaN, else the first of equal largest values (shepperd);
 * - a comparison with NaN is false: ok = |F| > eps is false (b3_des = a3), u1 != u1_raw is true. */
#include "position.h"

#include <math.h>
#include <stddef.h>

/* np.maximum: a NaN operand wins */
static double max_nan(double a, double b)
{
    return (a >= b || isnan(a)) ? a : b;
}

/* np.clip(x, lo, hi) = min(max(x, lo), hi), a NaN of any operand propagated */
static double clip_nan(double x, double lo, double hi)
{
    double y = isnan(x) ? x : (x > lo ? x : lo);
    return isnan(y) ? y : (y < hi ? y : hi);
}

/* _dot, np.einsum("i,i->") of 3-vectors, in the order numpy's einsum adds them: two lanes for
 * operands contiguous along i (dot3), in order when one is strided, R's column (dot3_col) */
static double dot3(const double *a, const double *b)
{
    return (a[0] * b[0] + a[2] * b[2]) + a[1] * b[1];
}

static double dot3_col(const double *a, const double *b)
{
    return (a[0] * b[0] + a[1] * b[1]) + a[2] * b[2];
}

/* np.linalg.norm of k components: the squares added in order */
static double norm(const double *a, int k)
{
    double s = a[0] * a[0];
    int i;
    for (i = 1; i < k; i++)
        s += a[i] * a[i];
    return sqrt(s);
}

/* _cross: out = a x b */
static void cross3(const double *a, const double *b, double *out)
{
    out[0] = a[1] * b[2] - a[2] * b[1];
    out[1] = a[2] * b[0] - a[0] * b[2];
    out[2] = a[0] * b[1] - a[1] * b[0];
}

/* rotations.quat_from_matrix of one matrix M[r][c] (row-major): Shepperd's method, candidate k
 * is 4 q_k q, the largest pivot of (tr, r00, r11, r22) picked as np.argmax picks it */
static void shepperd(const double *M, double *q)
{
    const double r00 = M[0], r01 = M[1], r02 = M[2];
    const double r10 = M[3], r11 = M[4], r12 = M[5];
    const double r20 = M[6], r21 = M[7], r22 = M[8];
    const double tr = r00 + r11 + r22;
    const double pivot[4] = {tr, r00, r11, r22};
    double best = pivot[0], nrm, sign;
    int k = 0, i;
    if (!isnan(best)) {
        for (i = 1; i < 4; i++) {
            if (pivot[i] > best || isnan(pivot[i])) {
                best = pivot[i];
                k = i;
                if (isnan(best))
                    break;
            }
        }
    }
    switch (k) {
    case 0:
        q[0] = 1 + tr; q[1] = r21 - r12; q[2] = r02 - r20; q[3] = r10 - r01;
        break;
    case 1:
        q[0] = r21 - r12; q[1] = 1 + 2 * r00 - tr; q[2] = r01 + r10; q[3] = r02 + r20;
        break;
    case 2:
        q[0] = r02 - r20; q[1] = r01 + r10; q[2] = 1 + 2 * r11 - tr; q[3] = r12 + r21;
        break;
    default:
        q[0] = r10 - r01; q[1] = r02 + r20; q[2] = r12 + r21; q[3] = 1 + 2 * r22 - tr;
        break;
    }
    nrm = norm(q, 4);
    for (i = 0; i < 4; i++)
        q[i] = q[i] / nrm;
    /* w >= 0: q and -q are the same rotation */
    sign = q[0] < 0 ? -1.0 : 1.0;
    for (i = 0; i < 4; i++)
        q[i] = q[i] * sign;
}

void ms_quat_from_matrix(int n, const double *R, double *q)
{
    int i;
    for (i = 0; i < n; i++)
        shepperd(R + 9 * i, q + 4 * i);
}

void ms_matrix_from_quat(int n, const double *q, double *R)
{
    int i;
    for (i = 0; i < n; i++) {
        const double *qi = q + 4 * i;
        const double nrm = norm(qi, 4);
        const double w = qi[0] / nrm, x = qi[1] / nrm, y = qi[2] / nrm, z = qi[3] / nrm;
        double *M = R + 9 * i;
        M[0] = 1 - 2 * (y * y + z * z);
        M[1] = 2 * (x * y - w * z);
        M[2] = 2 * (x * z + w * y);
        M[3] = 2 * (x * y + w * z);
        M[4] = 1 - 2 * (x * x + z * z);
        M[5] = 2 * (y * z - w * x);
        M[6] = 2 * (x * z - w * y);
        M[7] = 2 * (y * z + w * x);
        M[8] = 1 - 2 * (x * x + y * y);
    }
}

/* the per-row constants of one call */
typedef struct {
    double m, g, max_thrust, dt, drag_linear, drag_rotor, eps;
    int drag;
} consts_t;

/* One vehicle's tick (ms_position_update's row): its state, reference and gains in, its
 * integral updated, its outputs out.  rp, rv, ra, rj: the reference's position, velocity,
 * acceleration and jerk (3 each). */
static void position_row(const consts_t *k, const double *pos, const double *vel, const double *Ri,
                         const double *rp, const double *rv, const double *ra, const double *j,
                         double yaw, double yaw_rate, const double *kp, const double *kv,
                         const double *ki, const double *i_max, const uint8_t *i_on,
                         double tan_max_tilt, double *integral, double *quat, double *thrust,
                         double *body_rates, double *Rd, uint8_t *saturated)
{
    const double m = k->m, dt = k->dt;
    const double b3_m[3] = {Ri[2], Ri[5], Ri[8]};     /* measured b3: R's third column */
    double e_p[3], F[3], b1[3], b2[3], b3[3], x_c[3], y_c[3], h_w[3];
    double Fz, h, h_max, scale, F_norm, F_safe, u1_raw, u1, nb2, k_h, d, p, q, r, cy, sy;
    int tilt_limited, ok, sat, c;

    /* eq. 5 (full form): F_des = -Kp e_p - Kv e_v - Ki int e_p + m g a3 + m a_T */
    for (c = 0; c < 3; c++) {
        const double e_v = vel[c] - rv[c];
        e_p[c] = pos[c] - rp[c];
        F[c] = -kp[c] * e_p[c] - kv[c] * e_v - ki[c] * integral[c] + m * ra[c];
    }
    F[2] += m * k->g;
    if (k->drag) {   /* Faessler et al. 2018: the drag at v_T, in-plane part on the measured b3 */
        d = dot3_col(rv, b3_m);
        for (c = 0; c < 3; c++)
            F[c] += k->drag_linear * rv[c] + k->drag_rotor * (rv[c] - d * b3_m[c]);
    }

    /* tilt limit: keep the vertical part (>= 0), shorten the horizontal one */
    Fz = max_nan(F[2], 0.0);
    h = norm(F, 2);
    h_max = Fz * tan_max_tilt;
    tilt_limited = h > h_max;
    scale = tilt_limited ? h_max / (h > 0 ? h : 1.0) : 1.0;
    F[0] = F[0] * scale;
    F[1] = F[1] * scale;
    F[2] = Fz;
    F_norm = norm(F, 3);
    ok = F_norm > k->eps;
    F_safe = ok ? F_norm : 1.0;
    for (c = 0; c < 3; c++)
        b3[c] = ok ? F[c] / F_safe : (c == 2 ? 1.0 : 0.0);

    /* eq. 5: u1 = F_des . b3 (measured b3), clamped to what the rotors give */
    u1_raw = dot3_col(F, b3_m);
    u1 = clip_nan(u1_raw, 0.0, k->max_thrust);
    sat = tilt_limited || (u1 != u1_raw);

    /* R_des from b3_des and psi_T (Mellinger & Kumar 2011, sec. IV) */
    cy = cos(yaw);
    sy = sin(yaw);
    x_c[0] = cy; x_c[1] = sy; x_c[2] = 0.0;
    y_c[0] = -sy; y_c[1] = cy; y_c[2] = 0.0;
    cross3(b3, x_c, b2);
    nb2 = norm(b2, 3);
    for (c = 0; c < 3; c++)
        b2[c] = b2[c] / nb2;
    cross3(b2, b3, b1);

    /* flatness feed-forward of the body rates (M&K eq. 7-8; exact r, position.py) */
    k_h = m / F_safe;
    d = dot3(b3, j);
    for (c = 0; c < 3; c++)
        h_w[c] = ok ? k_h * (j[c] - d * b3[c]) : 0.0;
    p = -dot3(h_w, b2);
    q = dot3(h_w, b1);
    r = (p * dot3(b3, x_c) + yaw_rate * dot3(b2, y_c)) / dot3(b1, x_c);

    /* integral with anti-windup: frozen while saturated, clamped to i_limit */
    for (c = 0; c < 3; c++) {
        const double grow = (!sat && i_on[c]) ? e_p[c] * dt : 0.0;
        integral[c] = clip_nan(integral[c] + grow, -i_max[c], i_max[c]);
    }

    for (c = 0; c < 3; c++) {      /* R_des: columns b1, b2, b3 */
        Rd[3 * c + 0] = b1[c];
        Rd[3 * c + 1] = b2[c];
        Rd[3 * c + 2] = b3[c];
    }
    shepperd(Rd, quat);
    *thrust = u1 / k->max_thrust;
    body_rates[0] = p;
    body_rates[1] = q;
    body_rates[2] = r;
    *saturated = (uint8_t)sat;
}

void ms_position_update(int n, const double *pos, const double *vel, const double *R,
                        const double *ref_pos, const double *ref_vel, const double *ref_acc,
                        const double *ref_jerk, const double *yaw, const double *yaw_rate,
                        const double *kp, const double *kv, const double *ki, const double *i_max,
                        const uint8_t *i_on, const double *tan_max_tilt, double mass, double g,
                        double max_thrust, double dt, int drag, double drag_linear, double drag_rotor,
                        double *integral, double *quat, double *thrust, double *body_rates,
                        double *R_des, uint8_t *saturated)
{
    const consts_t k = {mass, g, max_thrust, dt, drag_linear, drag_rotor, 1e-9 * mass * g, drag};
    int i;
    for (i = 0; i < n; i++) {
        const size_t v = 3 * (size_t)i;
        position_row(&k, pos + v, vel + v, R + 9 * (size_t)i, ref_pos + v, ref_vel + v, ref_acc + v,
                     ref_jerk + v, yaw[i], yaw_rate[i], kp + v, kv + v, ki + v, i_max + v, i_on + v,
                     tan_max_tilt[i], integral + v, quat + 4 * (size_t)i, thrust + i, body_rates + v,
                     R_des + 9 * (size_t)i, saturated + i);
    }
}

void ms_control_update(int n, const double *pos, const double *vel, const double *R, const double *ref,
                       const double *kp, const double *kv, const double *ki, const double *i_max,
                       const uint8_t *i_on, const double *tan_max_tilt, double mass, double g,
                       double max_thrust, double dt, int drag, double drag_linear, double drag_rotor,
                       const uint8_t *level, const uint8_t *descend, double failsafe_thrust,
                       double *integral, double *quat, double *thrust, double *body_rates,
                       double *R_des, uint8_t *saturated, uint8_t *finite)
{
    const consts_t k = {mass, g, max_thrust, dt, drag_linear, drag_rotor, 1e-9 * mass * g, drag};
    int i;
    for (i = 0; i < n; i++) {
        const size_t v = 3 * (size_t)i;
        const double *Ri = R + 9 * (size_t)i, *f = ref + MS_REF_STRIDE * (size_t)i;
        double *qi = quat + 4 * (size_t)i, *wi = body_rates + v;
        int fin;
        position_row(&k, pos + v, vel + v, Ri, f + MS_REF_POS, f + MS_REF_VEL, f + MS_REF_ACC,
                     f + MS_REF_JERK, f[MS_REF_YAW], f[MS_REF_YAW_RATE], kp + v, kv + v, ki + v,
                     i_max + v, i_on + v, tan_max_tilt[i], integral + v, qi, thrust + i, wi,
                     R_des + 9 * (size_t)i, saturated + i);
        /* one sum per vehicle, as group_node's numpy did: a NaN or an infinity anywhere makes
         * it non-finite */
        fin = isfinite((((qi[0] + qi[1]) + qi[2]) + qi[3]) + ((wi[0] + wi[1]) + wi[2]) + thrust[i]);
        finite[i] = (uint8_t)(fin != 0);
        if (level[i] || !fin) {
            /* failsafe.failsafe_attitude: level at the heading of R, no rates, descend or idle */
            const double psi = atan2(Ri[3], Ri[0]);
            const double zero = 0 * psi;
            qi[0] = cos(psi / 2);
            qi[1] = zero;
            qi[2] = zero;
            qi[3] = sin(psi / 2);
            wi[0] = wi[1] = wi[2] = 0.0;
            thrust[i] = descend[i] ? failsafe_thrust : 0.0;
        }
    }
}
