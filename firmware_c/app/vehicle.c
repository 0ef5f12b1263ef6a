#include "vehicle.h"
#include "geofence.h"
#include "fw_config.h"
#include "airframe_gen.h"
#include <string.h>

void vehicle_init(vehicle_t *self, uint8_t sysid)
{
    memset(self, 0, sizeof *self);
    params_defaults(&self->params);
    estimator_init(&self->est);
    failsafe_init(&self->fs);
    mav_adapter_init(&self->mav, sysid);
    self->setpoint.q = q_identity();
    self->est_out.q = q_identity();
}

int vehicle_rx(vehicle_t *self, const uint8_t *bytes, int len)
{
    return mav_adapter_rx(&self->mav, &self->params, self->fs.state, bytes, len, &self->inbox);
}

int vehicle_rx_wired(vehicle_t *self, const uint8_t *bytes, int len)
{
    return mav_adapter_rx_wired(&self->mav, &self->params, self->fs.state, bytes, len, &self->inbox);
}

int vehicle_rx_packet(vehicle_t *self, const uint8_t *bytes, int len)
{
    return mav_adapter_rx_packet(&self->mav, &self->params, self->fs.state, bytes, len, &self->inbox);
}

int vehicle_tx(vehicle_t *self, uint8_t *buf, int cap)
{
    return mav_adapter_tx(&self->mav, buf, cap);
}

int vehicle_signing(const vehicle_t *self, uint8_t key[32], uint64_t *timestamp)
{
    if (!self->mav.signing_on) {
        return 0;
    }
    memcpy(key, self->mav.signing.secret_key, 32);
    *timestamp = self->mav.signing.timestamp;
    return 1;
}

void vehicle_set_signing_key(vehicle_t *self, const uint8_t key[32], uint64_t timestamp)
{
    mav_adapter_set_key(&self->mav, key, timestamp);
}

static uint32_t seconds_to_ticks(float s)
{
    return (uint32_t)(s * (float)FW_RATE_HZ + 0.5f);
}

/* level attitude keeping the current heading: the twist about world z of q */
static quat_t level_of(quat_t q)
{
    q.x = 0.0f;
    q.y = 0.0f;
    return q_normalize(q);   /* w = z = 0 (exactly inverted, heading undefined): identity */
}

void vehicle_step(vehicle_t *self, const vehicle_in_t *in, vehicle_out_t *out)
{
    const fw_params_t *p = &self->params;
    estimator_in_t ei;
    failsafe_in_t fi;
    failsafe_out_t fo;
    geofence_t fence;
    mav_inbox_t inbox = self->inbox;
    int i;

    memset(&self->inbox, 0, sizeof self->inbox);
    if (inbox.has_setpoint) {
        self->setpoint = inbox.setpoint;
    }

    ei.gyro = in->gyro;
    ei.accel = in->accel;
    ei.has_mocap = inbox.has_mocap;
    ei.q_mocap = inbox.q_mocap;
    ei.dt = FW_DT;
    ei.gains = p->est;
    estimator_step(&self->est, &ei, &self->est_out);

    fi.arm = inbox.arm;
    fi.disarm = inbox.disarm;
    fi.terminate = inbox.terminate;
    if (inbox.has_mocap_pos) {
        self->p_mocap = inbox.p_mocap;
        self->p_known = 1;
    }
    fence.enabled = p->gf_enable > 0.5f;
    fence.min = v3(p->gf_min_x, p->gf_min_y, 0.0f);
    fence.max = v3(p->gf_max_x, p->gf_max_y, p->gf_max_z);
    self->outside = self->p_known && geofence_outside(&fence, self->p_mocap);
    fi.setpoint = inbox.has_setpoint && !self->outside;   /* outside the fence: setpoints ignored */
    fi.sp_timeout_ticks = seconds_to_ticks(p->fs_sp_timeout);
    fi.disarm_timeout_ticks = seconds_to_ticks(p->fs_disarm_timeout);
    fi.armed_timeout_ticks = seconds_to_ticks(p->fs_armed_timeout);
    failsafe_step(&self->fs, &fi, &fo);

    self->moment_cmd = v3(0.0f, 0.0f, 0.0f);
    self->thrust_cmd = 0.0f;
    if (fo.output == FS_OUT_SETPOINT || fo.output == FS_OUT_LEVEL) {
        att_ctrl_in_t ai;
        att_ctrl_out_t ao;
        mixer_in_t mi;
        mixer_out_t mo;
        float thrust_norm;
        if (fo.output == FS_OUT_SETPOINT) {
            ai.q_des = self->setpoint.q;
            ai.w_des = self->setpoint.w;
            ai.rate_only = self->setpoint.rate_only;
            thrust_norm = self->setpoint.thrust;
        } else {
            ai.q_des = level_of(self->est_out.q);
            ai.w_des = v3(0.0f, 0.0f, 0.0f);
            ai.rate_only = 0;
            thrust_norm = p->fs_thrust;
        }
        ai.q = self->est_out.q;
        ai.w = self->est_out.rates;
        ai.gains = p->att;
        att_ctrl_step(&self->att, &ai, &ao);

        mi.thrust = thrust_norm * AIRFRAME_MAX_THRUST_N;
        mi.moments = ao.moments;
        mixer_step(&self->mix, &mi, &mo);
        self->mixer_clipped += (uint32_t)mo.clipped;
        self->moment_cmd = ao.moments;
        self->thrust_cmd = mi.thrust;
        for (i = 0; i < 4; i++) {
            out->rotor_speed[i] = mo.rotor_speed[i];
        }
    } else {
        float w = fo.output == FS_OUT_IDLE ? AIRFRAME_ROTOR_SPEED_MIN : 0.0f;
        for (i = 0; i < 4; i++) {
            out->rotor_speed[i] = w;
        }
    }
    out->state = fo.state;
    self->ticks++;

    {
        mav_telemetry_t tel;
        tel.state = fo.state;
        tel.q = self->est_out.q;
        tel.rates = self->est_out.rates;
        tel.ticks = self->ticks;
        tel.mixer_clipped = self->mixer_clipped;
        tel.battery_v = in->battery_v;
        tel.battery_a = in->battery_a;
        tel.fence_enabled = fence.enabled;
        tel.fence_breached = self->outside;
        mav_adapter_tick(&self->mav, p, &tel);
    }
}
