/*
 * Host (loopback) app: the host fleet, implements sim_api.h over an array of vehicle_t in memory the
 * caller owns. The fleet's header records n, so a bad index is refused, not followed.
 */
#include "sim_api.h"
#include "vehicle.h"
#include <math.h>
#include <string.h>

#define FLEET_MAGIC 0x4d535746u   /* "MSWF" */

typedef struct {
    uint32_t magic;
    int32_t n;
    uint8_t sysid[256];
    float battery_v[256], battery_a[256];   /* the packs' readings (fw_fleet_set_battery), NaN: none */
    vehicle_t v[1];               /* n of them (sized by fw_fleet_size) */
} fleet_t;

size_t fw_fleet_size(int n)
{
    return n > 0 ? sizeof(fleet_t) + (size_t)(n - 1) * sizeof(vehicle_t) : 0;
}

static vehicle_t *at(void *fleet, int i)
{
    fleet_t *f = (fleet_t *)fleet;
    return (f && f->magic == FLEET_MAGIC && i >= 0 && i < f->n) ? &f->v[i] : 0;
}

int fw_fleet_init(void *fleet, int n, const uint8_t *sysids)
{
    fleet_t *f = (fleet_t *)fleet;
    int i;
    if (!f || n <= 0 || n > 256 || !sysids) {
        return -1;
    }
    f->magic = FLEET_MAGIC;
    f->n = n;
    for (i = 0; i < n; i++) {
        f->sysid[i] = sysids[i];
        f->battery_v[i] = f->battery_a[i] = NAN;
        vehicle_init(&f->v[i], sysids[i]);
    }
    return 0;
}

/* One vehicle's 600 Hz step on its IMU sample; its four rotor speeds into out. */
static void step_one(void *fleet, vehicle_t *v, int i, vec3_t gyro, vec3_t accel, float out4[4])
{
    vehicle_in_t in;
    vehicle_out_t out;
    int k;
    in.gyro = gyro;
    in.accel = accel;
    in.battery_v = ((fleet_t *)fleet)->battery_v[i];
    in.battery_a = ((fleet_t *)fleet)->battery_a[i];
    vehicle_step(v, &in, &out);
    for (k = 0; k < 4; k++) {
        out4[k] = out.rotor_speed[k];
    }
}

void fw_fleet_step(void *fleet, int n, const float *gyro, const float *accel, float *rotor_cmd)
{
    int i;
    for (i = 0; i < n; i++) {
        vehicle_t *v = at(fleet, i);
        if (!v) {
            return;
        }
        step_one(fleet, v, i, v3(gyro[3 * i], gyro[3 * i + 1], gyro[3 * i + 2]),
                 v3(accel[3 * i], accel[3 * i + 1], accel[3 * i + 2]), &rotor_cmd[4 * i]);
    }
}

/* The same on the plant's float64 arrays: rounded to float once, here. */
void fw_fleet_step_f64(void *fleet, int n, const double *gyro, const double *accel, double *rotor_cmd)
{
    int i, k;
    for (i = 0; i < n; i++) {
        vehicle_t *v = at(fleet, i);
        float out4[4];
        if (!v) {
            return;
        }
        step_one(fleet, v, i, v3((float)gyro[3 * i], (float)gyro[3 * i + 1], (float)gyro[3 * i + 2]),
                 v3((float)accel[3 * i], (float)accel[3 * i + 1], (float)accel[3 * i + 2]), out4);
        for (k = 0; k < 4; k++) {
            rotor_cmd[4 * i + k] = (double)out4[k];
        }
    }
}

void fw_fleet_set_battery(void *fleet, int n, const float *volts, const float *amps)
{
    int i;
    for (i = 0; i < n && at(fleet, i); i++) {
        ((fleet_t *)fleet)->battery_v[i] = volts[i];
        ((fleet_t *)fleet)->battery_a[i] = amps[i];
    }
}

int fw_rx(void *fleet, int i, const uint8_t *bytes, int len)
{
    vehicle_t *v = at(fleet, i);
    return (v && bytes && len > 0) ? vehicle_rx_packet(v, bytes, len) : 0;
}

int fw_fleet_rx(void *fleet, int count, const int32_t *vehicle, const int32_t *end, const uint8_t *bytes)
{
    int k, frames = 0;
    int32_t start = 0;
    if (!vehicle || !end || !bytes) {
        return 0;
    }
    for (k = 0; k < count; k++) {
        vehicle_t *v = at(fleet, vehicle[k]);
        if (v && end[k] > start) {
            frames += vehicle_rx_packet(v, bytes + start, (int)(end[k] - start));
        }
        if (end[k] > start) {
            start = end[k];
        }
    }
    return frames;
}

int fw_rx_wired(void *fleet, int i, const uint8_t *bytes, int len)
{
    vehicle_t *v = at(fleet, i);
    return (v && bytes && len > 0) ? vehicle_rx_wired(v, bytes, len) : 0;
}

int fw_tx(void *fleet, int i, uint8_t *buf, int cap)
{
    vehicle_t *v = at(fleet, i);
    return (v && buf && cap > 0) ? vehicle_tx(v, buf, cap) : 0;
}

int fw_fleet_tx(void *fleet, int n, uint8_t *buf, int cap, int32_t *end)
{
    int i, len = 0;
    for (i = 0; i < n; i++) {
        vehicle_t *v = at(fleet, i);
        int k;
        while (v && buf && len < cap && (k = vehicle_tx(v, buf + len, cap - len)) > 0) {
            len += k;
        }
        if (end) {
            end[i] = len;
        }
    }
    return len;
}

void fw_status(const void *fleet, int i, fw_status_t *out)
{
    const vehicle_t *v = at((void *)fleet, i);
    memset(out, 0, sizeof *out);
    if (!v) {
        out->state = -1;
        return;
    }
    out->state = (int32_t)v->fs.state;
    out->q_est[0] = v->est_out.q.w; out->q_est[1] = v->est_out.q.x;
    out->q_est[2] = v->est_out.q.y; out->q_est[3] = v->est_out.q.z;
    out->gyro_bias_est[0] = v->est.bias.x; out->gyro_bias_est[1] = v->est.bias.y;
    out->gyro_bias_est[2] = v->est.bias.z;
    out->rates_filtered[0] = v->est_out.rates.x; out->rates_filtered[1] = v->est_out.rates.y;
    out->rates_filtered[2] = v->est_out.rates.z;
    out->moment_cmd[0] = v->moment_cmd.x; out->moment_cmd[1] = v->moment_cmd.y;
    out->moment_cmd[2] = v->moment_cmd.z;
    out->thrust_cmd = v->thrust_cmd;
    out->mixer_clipped = v->mixer_clipped;
    out->rx_frames = v->mav.rx_frames;
    out->rx_bad_crc = v->mav.rx_bad_crc;
    out->rx_dropped = v->mav.rx_dropped;
    out->setpoints_accepted = v->mav.setpoints_accepted;
    out->setpoints_rejected = v->mav.setpoints_rejected;
    out->tx_overflow = v->mav.tx_overflow;
    out->ticks = v->ticks;
    out->rx_bad_signature = v->mav.rx_bad_signature;
    out->outside_fence = v->outside;
    out->rx_resync = v->mav.rx_resync;
    out->rx_ignored = v->mav.rx_ignored;
}

void fw_reset(void *fleet, int i)
{
    fleet_t *f = (fleet_t *)fleet;
    vehicle_t *v = at(fleet, i);
    if (v) {
        int on = v->mav.signing_on;
        mavlink_signing_t keep = v->mav.signing;
        mavlink_signing_streams_t seen = v->mav.signing_streams;
        vehicle_init(v, f->sysid[i]);
        if (on) {                          /* what a real vehicle keeps in flash across a reboot */
            mav_adapter_set_key(&v->mav, keep.secret_key, keep.timestamp);
            v->mav.signing_streams = seen;
        }
    }
}

void fw_set_signing_key(void *fleet, int i, const uint8_t *key, uint64_t timestamp)
{
    vehicle_t *v = at(fleet, i);
    if (v && key) {
        mav_adapter_set_key(&v->mav, key, timestamp);
    }
}
