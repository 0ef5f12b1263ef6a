#include "core_api.h"
#include "estimator.h"
#include "att_ctrl.h"
#include "mixer.h"
#include "params.h"

static quat_t qa(const float *a) { quat_t q; q.w = a[0]; q.x = a[1]; q.y = a[2]; q.z = a[3]; return q; }
static vec3_t va(const float *a) { return v3(a[0], a[1], a[2]); }
static void put3(float *d, vec3_t v) { d[0] = v.x; d[1] = v.y; d[2] = v.z; }

int fwc_estimator_step(float *q, float *bias, int *initialised, float *mocap_age, const float *params,
                       const float *gyro, const float *accel, const float *q_mocap,
                       float dt, float *rates_out)
{
    fw_params_t p;
    estimator_t s;
    estimator_in_t in;
    estimator_out_t out;
    int i;
    params_defaults(&p);
    for (i = 0; i < params_count(); i++) {
        if (params_writable(i) && params_set(&p, i, params[i]) != 0) {
            return i;
        }
    }
    s.q = qa(q);
    s.bias = va(bias);
    s.initialised = *initialised;
    s.mocap_age = *mocap_age;
    in.gyro = va(gyro);
    in.accel = va(accel);
    in.has_mocap = q_mocap != 0;
    in.q_mocap = q_mocap ? qa(q_mocap) : q_identity();
    in.dt = dt;
    in.gains = p.est;
    estimator_step(&s, &in, &out);
    q[0] = s.q.w; q[1] = s.q.x; q[2] = s.q.y; q[3] = s.q.z;
    put3(bias, s.bias);
    *initialised = s.initialised;
    *mocap_age = s.mocap_age;
    put3(rates_out, out.rates);
    return -1;
}

void fwc_att_ctrl(const float *q, const float *w, const float *q_des, const float *w_des,
                  int rate_only, const float *kr, const float *kw,
                  float *moments, float *e_r, float *e_w)
{
    att_ctrl_t s = {0};
    att_ctrl_in_t in;
    att_ctrl_out_t out;
    in.q = qa(q);
    in.w = va(w);
    in.q_des = qa(q_des);
    in.w_des = va(w_des);
    in.rate_only = rate_only;
    in.gains.kr = va(kr);
    in.gains.kw = va(kw);
    att_ctrl_step(&s, &in, &out);
    put3(moments, out.moments);
    put3(e_r, out.e_r);
    put3(e_w, out.e_w);
}

int fwc_mixer(float thrust, const float *moments, float *rotor_speed)
{
    mixer_t s = {0};
    mixer_in_t in;
    mixer_out_t out;
    int i;
    in.thrust = thrust;
    in.moments = va(moments);
    mixer_step(&s, &in, &out);
    for (i = 0; i < 4; i++) {
        rotor_speed[i] = out.rotor_speed[i];
    }
    return out.clipped;
}

int fwc_param_count(void) { return params_count(); }

const char *fwc_param_name(int index) { return params_name(index); }

int fwc_param_info(int index, float *def, float *lo, float *hi)
{
    *def = params_default(index);
    *lo = params_min(index);
    *hi = params_max(index);
    return params_writable(index);
}
