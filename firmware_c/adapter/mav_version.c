/*
 * The autopilot version (mav_protocols.h): AUTOPILOT_VERSION, sent on
 * MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES and on REQUEST_MESSAGE of it (mav_command.c).
 * Its capability bits say what the vehicle speaks. Owns no field of mav_adapter_t.
 */
#include "mav_protocols.h"
#include <string.h>

/* flight_sw_version: major, minor, patch, type (microswarm 0.1.0, dev) */
#define FW_VERSION_WORD ((0u << 24) | (1u << 16) | (0u << 8) | (uint32_t)FIRMWARE_VERSION_TYPE_DEV)

void mav_version_send(mav_adapter_t *self)
{
    mavlink_autopilot_version_t v;
    memset(&v, 0, sizeof v);
    /* what it speaks; no MISSION_*, FTP or position targets, so tools do not try them */
    v.capabilities = MAV_PROTOCOL_CAPABILITY_MAVLINK2 | MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                     | MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST | MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                     | MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION;
    v.flight_sw_version = FW_VERSION_WORD;
    v.uid = self->sysid;
    v.vendor_id = 0;
    v.product_id = 0;
    /* flight_custom_version stays zero: tools read it as a git hash and a vendor version */
    MAV_SEND(self, AUTOPILOT_VERSION, &v);
}
