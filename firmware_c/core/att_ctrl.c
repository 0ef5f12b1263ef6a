#include "att_ctrl.h"

void att_ctrl_step(att_ctrl_t *self, const att_ctrl_in_t *in, att_ctrl_out_t *out)
{
    (void)self;
    if (in->rate_only) {
        out->e_r = v3(0.0f, 0.0f, 0.0f);
        out->e_w = v3_sub(in->w, in->w_des);
    } else {
        /* R(q) and R(-q) are equal, so antipodal quaternions give the same moments */
        mat3_t r = q_to_mat(in->q);
        mat3_t r_des = q_to_mat(in->q_des);
        mat3_t a = m3_mul(m3_transpose(r_des), r);     /* R_des^T R */
        mat3_t b = m3_transpose(a);                    /* R^T R_des */
        int i, j;
        for (i = 0; i < 3; i++) {
            for (j = 0; j < 3; j++) {
                a.m[i][j] -= b.m[i][j];
            }
        }
        /* eq. 6: e_R = 1/2 (R_des^T R - R^T R_des)^vee */
        out->e_r = v3_scale(m3_vee(a), 0.5f);
        /* e_w = w - R^T R_des w_des: the feed-forward rate brought into the current body */
        out->e_w = v3_sub(in->w, m3_vec(b, in->w_des));
    }
    /* eq. 6: [u2, u3, u4] = -K_R e_R - K_w e_w */
    out->moments = v3_sub(v3_scale(v3_mul(in->gains.kr, out->e_r), -1.0f),
                          v3_mul(in->gains.kw, out->e_w));
}
