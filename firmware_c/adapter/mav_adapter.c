/*
 * MAVLink adapter, see mav_adapter.h: the init, the router that hands each good frame to
 * its sub-protocol (one per file, listed in mav_protocols.h), the per-tick senders in
 * order, and the frame conversions. Owns sysid.
 *
 * Frames (docs/conventions.md): R_ned_frd = T R_enu_flu F with T = [[0,1,0],[1,0,0],[0,0,-1]]
 * (180 deg about (1,1,0)/sqrt 2, quaternion (0, s, s, 0), s = 1/sqrt 2) and F = diag(1,-1,-1)
 * (180 deg about x, quaternion (0,1,0,0)). Both are their own inverse, so
 * q_ned = q_T (x) q_enu (x) q_F and q_enu = q_T (x) q_ned (x) q_F (the two sign flips of
 * the inverses cancel). Body vectors FRD <-> FLU: (x, -y, -z).
 */
#include "mav_protocols.h"
#include <string.h>

#define HALF_SQRT2 0.70710678f

static quat_t frame_flip(quat_t q)
{
    quat_t t, f;
    t.w = 0.0f; t.x = HALF_SQRT2; t.y = HALF_SQRT2; t.z = 0.0f;
    f.w = 0.0f; f.x = 1.0f; f.y = 0.0f; f.z = 0.0f;
    return q_mul(q_mul(t, q), f);
}

quat_t mav_q_ned_to_enu(quat_t q) { return frame_flip(q); }
quat_t mav_q_enu_to_ned(quat_t q) { return frame_flip(q); }
vec3_t mav_frd_flu(vec3_t v) { return v3(v.x, -v.y, -v.z); }

void mav_adapter_init(mav_adapter_t *self, uint8_t sysid)
{
    memset(self, 0, sizeof *self);   /* parser idle, tx seq 0, MAVLink 2, no signing */
    self->sysid = sysid;
    mav_param_init(self);
    mav_telemetry_init(self);
}

int mav_dispatch(mav_adapter_t *self, const mavlink_message_t *msg, fw_params_t *p, fw_state_t state,
                 mav_inbox_t *inbox, int wired)
{
    switch (msg->msgid) {
    case MAVLINK_MSG_ID_SETUP_SIGNING: return mav_signing_on_setup(self, msg, wired);
    case MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: return mav_offboard_on_setpoint(self, msg, inbox);
    case MAVLINK_MSG_ID_ATT_POS_MOCAP: return mav_offboard_on_mocap(msg, inbox);
    case MAVLINK_MSG_ID_COMMAND_LONG: return mav_command_on_long(self, msg, p, state, inbox);
    case MAVLINK_MSG_ID_COMMAND_INT: return mav_command_on_int(self, msg, p, state, inbox);
    case MAVLINK_MSG_ID_PARAM_SET: return mav_param_on_set(self, msg, p);
    case MAVLINK_MSG_ID_PARAM_REQUEST_READ: return mav_param_on_request_read(self, msg, p);
    case MAVLINK_MSG_ID_PARAM_REQUEST_LIST: return mav_param_on_request_list(self, msg);
    case MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
    case MAVLINK_MSG_ID_MISSION_COUNT:
    case MAVLINK_MSG_ID_MISSION_CLEAR_ALL: return mav_mission_on_request(self, msg);
    case MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: return mav_ftp_on_request(self, msg);
    case MAVLINK_MSG_ID_HEARTBEAT: return 1;   /* the base station's: accepted, nothing to do */
    default: return 0;
    }
}

void mav_adapter_tick(mav_adapter_t *self, const fw_params_t *params, const mav_telemetry_t *tel)
{
    mav_signing_tick(self);              /* the clock first: this tick's frames carry its time */
    mav_telemetry_tick(self, params, tel);
    mav_param_tick(self, params);        /* last: the list takes the room the streams left */
}
