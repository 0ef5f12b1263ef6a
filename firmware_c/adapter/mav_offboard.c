/*
 * Offboard inputs (mav_protocols.h): SET_ATTITUDE_TARGET (the setpoint, validated as
 * README "Setpoint validation" says) and ATT_POS_MOCAP (the mocap attitude and position),
 * converted from NED/FRD and put in the inbox for the next tick; nothing is answered.
 * Owns thrust_norm, setpoints_accepted and setpoints_rejected.
 *
 * Departures from the paper: the paper's radio protocol is custom and carries the
 * attitude gains in every command (3.3); here MAVLink SET_ATTITUDE_TARGET carries
 * attitude, body rates and thrust, and gains are parameters (PARAM_SET).
 */
#include "mav_protocols.h"
#include <math.h>

int mav_offboard_on_setpoint(mav_adapter_t *self, const mavlink_message_t *msg, mav_inbox_t *inbox)
{
    mavlink_set_attitude_target_t m;
    setpoint_t sp;
    quat_t q_ned;
    uint8_t mask;
    mavlink_msg_set_attitude_target_decode(msg, &m);
    if (!mav_for_us(self, m.target_system, 0)) {
        return 0;
    }
    mask = m.type_mask;
    q_ned.w = m.q[0]; q_ned.x = m.q[1]; q_ned.y = m.q[2]; q_ned.z = m.q[3];
    sp.rate_only = (mask & ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE) != 0;
    sp.q = mav_q_ned_to_enu(q_ned);   /* a rotation: keeps |q|, and NaN stays NaN */
    sp.w = mav_frd_flu(v3((mask & ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE) ? 0.0f : m.body_roll_rate,
                          (mask & ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE) ? 0.0f : m.body_pitch_rate,
                          (mask & ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE) ? 0.0f : m.body_yaw_rate));
    sp.thrust = (mask & ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE) ? self->thrust_norm : m.thrust;
    if (!setpoint_valid(&sp) || !isfinite(m.body_roll_rate) || !isfinite(m.body_pitch_rate)
        || !isfinite(m.body_yaw_rate) || !isfinite(m.thrust)) {
        self->setpoints_rejected++;
        return 1;
    }
    self->setpoints_accepted++;
    self->thrust_norm = sp.thrust;
    inbox->setpoint = sp;
    inbox->has_setpoint = 1;
    return 1;
}

int mav_offboard_on_mocap(const mavlink_message_t *msg, mav_inbox_t *inbox)
{
    mavlink_att_pos_mocap_t m;
    quat_t q;
    mavlink_msg_att_pos_mocap_decode(msg, &m);
    q.w = m.q[0]; q.x = m.q[1]; q.y = m.q[2]; q.z = m.q[3];
    if (!q_finite(q) || q_norm(q) < 0.5f) {
        return 0;
    }
    inbox->q_mocap = mav_q_ned_to_enu(q);
    inbox->has_mocap = 1;
    if (isfinite(m.x) && isfinite(m.y) && isfinite(m.z)) {
        inbox->p_mocap = v3(m.y, m.x, -m.z);          /* NED -> ENU (docs/conventions.md) */
        inbox->has_mocap_pos = 1;
    }
    return 1;
}
