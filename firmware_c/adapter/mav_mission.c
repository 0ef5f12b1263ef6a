/*
 * The mission protocol (mav_protocols.h; PX4 mavlink_mission), refused: the vehicle flies
 * setpoints, not missions, so every request that opens a transaction (MISSION_REQUEST_LIST,
 * MISSION_COUNT, MISSION_CLEAR_ALL) gets a MISSION_ACK MAV_MISSION_UNSUPPORTED at once
 * rather than a ground station's timeout. Owns no field of mav_adapter_t.
 */
#include "mav_protocols.h"
#include <string.h>

int mav_mission_on_request(mav_adapter_t *self, const mavlink_message_t *msg)
{
    mavlink_mission_ack_t a;
    uint8_t target, mission_type;
    switch (msg->msgid) {
    case MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
        target = mavlink_msg_mission_request_list_get_target_system(msg);
        mission_type = mavlink_msg_mission_request_list_get_mission_type(msg);
        break;
    case MAVLINK_MSG_ID_MISSION_COUNT:
        target = mavlink_msg_mission_count_get_target_system(msg);
        mission_type = mavlink_msg_mission_count_get_mission_type(msg);
        break;
    case MAVLINK_MSG_ID_MISSION_CLEAR_ALL:
        target = mavlink_msg_mission_clear_all_get_target_system(msg);
        mission_type = mavlink_msg_mission_clear_all_get_mission_type(msg);
        break;
    default:
        return 0;
    }
    if (!mav_for_us(self, target, 0)) {
        return 0;
    }
    memset(&a, 0, sizeof a);
    a.target_system = msg->sysid;
    a.target_component = msg->compid;
    a.type = MAV_MISSION_UNSUPPORTED;
    a.mission_type = mission_type;
    MAV_SEND(self, MISSION_ACK, &a);
    return 1;
}
