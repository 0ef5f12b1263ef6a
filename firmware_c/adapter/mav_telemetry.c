/*
 * Telemetry streams (mav_protocols.h), sent by mav_telemetry_tick once per tick, decimated
 * by phase accumulators (any rate in mHz steps, the first one on the first tick):
 * HEARTBEAT (FW_HEARTBEAT_HZ, and at once on every state change) with EXTENDED_SYS_STATE,
 * ATTITUDE_QUATERNION (TEL_ATT_HZ), SYS_STATUS (TEL_SYS_HZ, and at once on a geofence
 * crossing). Owns att_phase, sys_phase, hb_phase, hb_state and sys_breached.
 */
#include "mav_protocols.h"
#include "fw_config.h"
#include "fw_assert.h"
#include "battery.h"
#include <string.h>

#define PHASE_FULL ((uint32_t)FW_RATE_HZ * 1000u)   /* telemetry phase, in mHz ticks */

/* HEARTBEAT system_status of each firmware state (indexed by fw_state_t) */
static const uint8_t status_of[] = {
    [FW_STATE_DISARMED] = MAV_STATE_STANDBY,
    [FW_STATE_ARMED] = MAV_STATE_ACTIVE,
    [FW_STATE_FLYING] = MAV_STATE_ACTIVE,
    [FW_STATE_FAILSAFE] = MAV_STATE_CRITICAL,
    [FW_STATE_TERMINATED] = MAV_STATE_FLIGHT_TERMINATION,
};
FW_STATIC_ASSERT(sizeof status_of / sizeof status_of[0] == FW_STATE_COUNT, status_of_has_one_row_per_fw_state);

void mav_telemetry_init(mav_adapter_t *self)
{
    self->att_phase = self->sys_phase = self->hb_phase = PHASE_FULL;   /* each due on the first tick */
    self->hb_state = -1;
}

void mav_telemetry_request_heartbeat(mav_adapter_t *self) { self->hb_state = -1; }
void mav_telemetry_request_sys_status(mav_adapter_t *self) { self->sys_phase = PHASE_FULL; }

/* accumulator decimation: fires rate_hz times per FW_RATE_HZ ticks for any rate (in
 * mHz steps), the first time on the first tick (the phases start full) */
static int due(uint32_t *phase, float rate_hz)
{
    uint32_t step = rate_hz > 0.0f ? (uint32_t)(rate_hz * 1000.0f + 0.5f) : 0u;
    int fire = step > 0u && *phase >= PHASE_FULL;
    if (fire) {
        *phase -= PHASE_FULL;
    }
    *phase = *phase < PHASE_FULL ? *phase + step : *phase;   /* rate 0: held, fires on re-enable */
    return fire;
}

static uint16_t sat16(uint32_t v) { return v > 0xFFFFu ? 0xFFFFu : (uint16_t)v; }

static void send_heartbeat(mav_adapter_t *self, fw_state_t state)
{
    mavlink_heartbeat_t hb;
    int armed = state == FW_STATE_ARMED || state == FW_STATE_FLYING || state == FW_STATE_FAILSAFE;
    memset(&hb, 0, sizeof hb);
    hb.type = MAV_TYPE_QUADROTOR;
    hb.autopilot = MAV_AUTOPILOT_GENERIC;
    /* no CUSTOM_MODE_ENABLED: tools would name the state with another autopilot's modes
     * (ArduCopter's for a generic quadrotor); custom_mode still carries it, as README
     * "Vehicle states in ground stations" documents: 0 disarmed .. 4 terminated */
    hb.base_mode = (uint8_t)(MAV_MODE_FLAG_STABILIZE_ENABLED | MAV_MODE_FLAG_GUIDED_ENABLED
                             | (armed ? MAV_MODE_FLAG_SAFETY_ARMED : 0));
    hb.custom_mode = (uint32_t)state;
    hb.system_status = status_of[state];
    hb.mavlink_version = 3;
    MAV_SEND(self, HEARTBEAT, &hb);
}

void mav_telemetry_send_extended_state(mav_adapter_t *self, fw_state_t state)
{
    mavlink_extended_sys_state_t e;
    memset(&e, 0, sizeof e);
    e.vtol_state = MAV_VTOL_STATE_UNDEFINED;
    e.landed_state = (state == FW_STATE_FLYING || state == FW_STATE_FAILSAFE) ? MAV_LANDED_STATE_IN_AIR
                                                                              : MAV_LANDED_STATE_ON_GROUND;
    MAV_SEND(self, EXTENDED_SYS_STATE, &e);
}

static void send_attitude(mav_adapter_t *self, const mav_telemetry_t *tel, uint32_t time_ms)
{
    mavlink_attitude_quaternion_t a;
    quat_t q = mav_q_enu_to_ned(tel->q);
    vec3_t w = mav_frd_flu(tel->rates);
    memset(&a, 0, sizeof a);
    a.time_boot_ms = time_ms;
    a.q1 = q.w; a.q2 = q.x; a.q3 = q.y; a.q4 = q.z;
    a.rollspeed = w.x; a.pitchspeed = w.y; a.yawspeed = w.z;
    MAV_SEND(self, ATTITUDE_QUATERNION, &a);
}

static void send_sys_status(mav_adapter_t *self, const mav_telemetry_t *tel)
{
    /* errors_count1 = setpoints rejected, 2 = mixer clipped ticks, 3 = tx bytes dropped */
    mavlink_sys_status_t s;
    uint32_t sensors = MAV_SYS_STATUS_SENSOR_3D_GYRO | MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | MAV_SYS_STATUS_PREARM_CHECK;
    /* pre-arm check healthy whenever an arm request would be taken: not terminated */
    uint32_t healthy = tel->state == FW_STATE_TERMINATED ? sensors & ~(uint32_t)MAV_SYS_STATUS_PREARM_CHECK
                                                         : sensors;
    /* the geofence (core/geofence.h) is always present, enabled by GF_ENABLE, and healthy
     * unless breached: ground stations (MAVProxy) announce a breach when the health bit
     * is clear, whether or not the fence is enabled */
    uint32_t fence = MAV_SYS_STATUS_GEOFENCE;
    uint32_t bad = self->rx_bad_crc + self->rx_dropped;
    uint32_t all = bad + self->rx_frames;
    memset(&s, 0, sizeof s);
    s.onboard_control_sensors_present = sensors | fence;
    s.onboard_control_sensors_enabled = sensors | (tel->fence_enabled ? fence : 0u);
    s.onboard_control_sensors_health = healthy | (tel->fence_breached ? 0u : fence);
    s.voltage_battery = UINT16_MAX;      /* not measured */
    s.current_battery = -1;
    s.battery_remaining = -1;
    if (tel->battery_v > 0.0f && tel->battery_v < 65.0f) {        /* [mV] in a uint16 */
        int amps_known = tel->battery_a >= 0.0f && tel->battery_a < 327.0f;   /* [cA] in an int16 */
        s.voltage_battery = (uint16_t)(tel->battery_v * 1000.0f + 0.5f);
        s.current_battery = amps_known ? (int16_t)(tel->battery_a * 100.0f + 0.5f) : -1;
        s.battery_remaining = (int8_t)battery_remaining_percent(tel->battery_v, amps_known ? tel->battery_a : 0.0f);
    }
    s.drop_rate_comm = all ? sat16((uint32_t)(((uint64_t)bad * 10000u) / all)) : 0;
    s.errors_comm = sat16(bad);
    s.errors_count1 = sat16(self->setpoints_rejected);
    s.errors_count2 = sat16(tel->mixer_clipped);
    s.errors_count3 = sat16(self->tx_overflow);
    MAV_SEND(self, SYS_STATUS, &s);
}

void mav_telemetry_tick(mav_adapter_t *self, const fw_params_t *p, const mav_telemetry_t *tel)
{
    /* 1 Hz, and at once on every state change, so the base station sees each transition
     * (armed, failsafe, disarmed) within a tick rather than within a second */
    if (due(&self->hb_phase, (float)FW_HEARTBEAT_HZ) || (int)tel->state != self->hb_state) {
        send_heartbeat(self, tel->state);
        mav_telemetry_send_extended_state(self, tel->state);   /* landed state, with every heartbeat */
        self->hb_state = (int)tel->state;
    }
    if (due(&self->att_phase, p->tel_att_hz)) {
        send_attitude(self, tel, (uint32_t)(((uint64_t)tel->ticks * 1000u) / FW_RATE_HZ));
    }
    if (tel->fence_breached != self->sys_breached) {
        self->sys_phase = PHASE_FULL;                /* a breach, or its end: SYS_STATUS at once */
        self->sys_breached = tel->fence_breached;
    }
    if (due(&self->sys_phase, p->tel_sys_hz)) {
        send_sys_status(self, tel);
    }
}
