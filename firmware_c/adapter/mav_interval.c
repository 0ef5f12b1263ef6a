/*
 * Message intervals (mav_protocols.h): MAV_CMD_SET_MESSAGE_INTERVAL and
 * MAV_CMD_GET_MESSAGE_INTERVAL (through mav_command.c) for the streams whose rate is a
 * parameter (TEL_ATT_HZ, TEL_SYS_HZ) or fixed (HEARTBEAT, FW_HEARTBEAT_HZ); MESSAGE_INTERVAL
 * answers the GET. Owns no field of mav_adapter_t: the rates are parameters.
 */
#include "mav_protocols.h"
#include "fw_config.h"
#include <math.h>
#include <string.h>

/* the parameter holding a stream's rate, -1 if its rate is not settable */
static int stream_param(uint32_t msgid)
{
    switch (msgid) {
    case MAVLINK_MSG_ID_ATTITUDE_QUATERNION: return params_index("TEL_ATT_HZ");
    case MAVLINK_MSG_ID_SYS_STATUS: return params_index("TEL_SYS_HZ");
    default: return -1;
    }
}

uint8_t mav_interval_set(fw_params_t *p, uint32_t msgid, float interval_us)
{
    int i = stream_param(msgid);
    float hz;
    if (i < 0) {
        return msgid == MAVLINK_MSG_ID_HEARTBEAT ? MAV_RESULT_DENIED : MAV_RESULT_UNSUPPORTED;
    }
    if (!isfinite(interval_us) || (interval_us < 0.0f && interval_us != -1.0f)) {
        return MAV_RESULT_DENIED;
    }
    hz = interval_us == -1.0f ? 0.0f : interval_us == 0.0f ? params_default(i) : 1e6f / interval_us;
    return params_set(p, i, hz) == 0 ? MAV_RESULT_ACCEPTED : MAV_RESULT_DENIED;
}

void mav_interval_send(mav_adapter_t *self, const fw_params_t *p, uint32_t msgid)
{
    mavlink_message_interval_t mi;
    int i = stream_param(msgid);
    float hz = i >= 0 ? params_get(p, i) : msgid == MAVLINK_MSG_ID_HEARTBEAT ? (float)FW_HEARTBEAT_HZ : 0.0f;
    memset(&mi, 0, sizeof mi);
    mi.message_id = (uint16_t)msgid;
    mi.interval_us = hz > 0.0f ? (int32_t)(1e6f / hz) : (i >= 0 || msgid == MAVLINK_MSG_ID_HEARTBEAT ? -1 : 0);
    MAV_SEND(self, MESSAGE_INTERVAL, &mi);
}
