/*
 * The command protocol (mav_protocols.h): COMMAND_LONG and COMMAND_INT alike, every command
 * answered by its COMMAND_ACK, then by what it asked for (AUTOPILOT_VERSION,
 * EXTENDED_SYS_STATE, MESSAGE_INTERVAL) from the protocol that sends it. Arm, disarm and
 * terminate go to the inbox; the failsafe state machine acts on them at the next tick.
 * Owns no field of mav_adapter_t.
 */
#include "mav_protocols.h"
#include <math.h>
#include <string.h>

static void send_ack(mav_adapter_t *self, const mavlink_message_t *req, uint16_t cmd, uint8_t result)
{
    mavlink_command_ack_t ack;
    memset(&ack, 0, sizeof ack);
    ack.command = cmd;
    ack.result = result;
    ack.target_system = req->sysid;
    ack.target_component = req->compid;
    MAV_SEND(self, COMMAND_ACK, &ack);
}

static void on_any_command(mav_adapter_t *self, const mavlink_message_t *msg, uint16_t command,
                           float param1, float param2, fw_params_t *p, fw_state_t state, mav_inbox_t *inbox)
{
    uint8_t result = MAV_RESULT_UNSUPPORTED;
    int version = 0, extended = 0, interval = -1;
    if (command == MAV_CMD_COMPONENT_ARM_DISARM && isfinite(param1)) {
        int arm = param1 > 0.5f;
        if (arm && state == FW_STATE_TERMINATED) {
            result = MAV_RESULT_DENIED;                 /* latched until reset */
        } else {
            inbox->arm |= arm;
            inbox->disarm |= !arm;
            result = MAV_RESULT_ACCEPTED;
        }
    } else if (command == MAV_CMD_DO_FLIGHTTERMINATION && isfinite(param1)) {
        result = param1 > 0.5f ? MAV_RESULT_ACCEPTED : MAV_RESULT_DENIED;   /* no un-terminate */
        inbox->terminate |= param1 > 0.5f;
    } else if (command == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES) {
        result = MAV_RESULT_ACCEPTED;
        version = 1;
    } else if (command == MAV_CMD_REQUEST_MESSAGE && isfinite(param1)) {
        uint32_t id = (uint32_t)param1;
        result = MAV_RESULT_ACCEPTED;
        if (id == MAVLINK_MSG_ID_AUTOPILOT_VERSION) {
            version = 1;
        } else if (id == MAVLINK_MSG_ID_EXTENDED_SYS_STATE) {
            extended = 1;
        } else if (id == MAVLINK_MSG_ID_HEARTBEAT) {
            mav_telemetry_request_heartbeat(self);
        } else if (id == MAVLINK_MSG_ID_SYS_STATUS) {
            mav_telemetry_request_sys_status(self);
        } else {
            result = MAV_RESULT_UNSUPPORTED;
        }
    } else if (command == MAV_CMD_SET_MESSAGE_INTERVAL && isfinite(param1)) {
        result = mav_interval_set(p, (uint32_t)param1, param2);
    } else if (command == MAV_CMD_GET_MESSAGE_INTERVAL && isfinite(param1)) {
        result = MAV_RESULT_ACCEPTED;
        interval = (int)param1;
    }
    send_ack(self, msg, command, result);
    if (version) {
        mav_version_send(self);
    }
    if (extended) {
        mav_telemetry_send_extended_state(self, state);
    }
    if (interval >= 0) {
        mav_interval_send(self, p, (uint32_t)interval);
    }
}

int mav_command_on_long(mav_adapter_t *self, const mavlink_message_t *msg, fw_params_t *p, fw_state_t state,
                        mav_inbox_t *inbox)
{
    mavlink_command_long_t m;
    mavlink_msg_command_long_decode(msg, &m);
    if (!mav_for_us(self, m.target_system, 1)) {
        return 0;
    }
    on_any_command(self, msg, m.command, m.param1, m.param2, p, state, inbox);
    return 1;
}

int mav_command_on_int(mav_adapter_t *self, const mavlink_message_t *msg, fw_params_t *p, fw_state_t state,
                       mav_inbox_t *inbox)
{
    mavlink_command_int_t m;
    mavlink_msg_command_int_decode(msg, &m);
    if (!mav_for_us(self, m.target_system, 1)) {
        return 0;
    }
    on_any_command(self, msg, m.command, m.param1, m.param2, p, state, inbox);
    return 1;
}
