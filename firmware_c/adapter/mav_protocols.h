/*
 * Inside the MAVLink adapter (mav_adapter.h is its only public face; app/ does not include
 * this). One MAVLink sub-protocol per file, as PX4 keeps them in src/modules/mavlink
 * (mavlink_parameters, mavlink_ftp, mavlink_mission, mavlink_sign_control): each has its
 * handlers (int: 1 if the frame was for us and handled, 0 otherwise, counted rx_ignored)
 * and, where it sends on its own, a per-tick sender. Every frame goes out through
 * mav_send (mav_framing.c), the one packer.
 *
 * file             sub-protocol: in -> out
 * mav_adapter.c    init, the router (message id -> handler), the tick, the frame conversions
 * mav_framing.c    frames: the parser and its re-scan, the three rx paths, the tx ring, mav_send
 * mav_signing.c    MAVLink 2 signing: the key, SETUP_SIGNING (wire only), the signing clock
 * mav_command.c    COMMAND_LONG / COMMAND_INT -> COMMAND_ACK (arm, disarm, terminate, requests)
 * mav_interval.c   MAV_CMD_SET/GET_MESSAGE_INTERVAL -> MESSAGE_INTERVAL (the rates are parameters)
 * mav_version.c    MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, REQUEST_MESSAGE -> AUTOPILOT_VERSION
 * mav_param.c      PARAM_SET, PARAM_REQUEST_READ / _LIST -> PARAM_VALUE, PARAM_ERROR; the list per tick
 * mav_mission.c    MISSION_REQUEST_LIST / _COUNT / _CLEAR_ALL -> MISSION_ACK refusal
 * mav_ftp.c        FILE_TRANSFER_PROTOCOL -> its NAK
 * mav_offboard.c   SET_ATTITUDE_TARGET, ATT_POS_MOCAP -> the inbox
 * mav_telemetry.c  per tick: HEARTBEAT, EXTENDED_SYS_STATE, ATTITUDE_QUATERNION, SYS_STATUS
 * Each file's opening comment names the fields of mav_adapter_t it owns: no other adapter file
 * writes them (mav_adapter_init clears them all first).
 */
#ifndef MAV_PROTOCOLS_H
#define MAV_PROTOCOLS_H
#include "mav_adapter.h"

/* ---- mav_framing.c: the one packer; the generated headers' own constants, so the
 * payload layout is theirs ---- */
void mav_send(mav_adapter_t *self, uint32_t msgid, const void *payload, uint8_t len, uint8_t min_len,
              uint8_t crc_extra);
#define MAV_SEND(self, NAME, pkt) \
    mav_send((self), MAVLINK_MSG_ID_##NAME, (pkt), MAVLINK_MSG_ID_##NAME##_LEN, \
             MAVLINK_MSG_ID_##NAME##_MIN_LEN, MAVLINK_MSG_ID_##NAME##_CRC)

/* a message's target is this vehicle (or, where the protocol allows it, every system: 0) */
static inline int mav_for_us(const mav_adapter_t *self, uint8_t target, int allow_broadcast)
{
    return target == self->sysid || (allow_broadcast && target == 0);
}

/* ---- mav_adapter.c: the router, called by the parser for every good frame ---- */
int mav_dispatch(mav_adapter_t *self, const mavlink_message_t *msg, fw_params_t *p, fw_state_t state,
                 mav_inbox_t *inbox, int wired);

/* ---- mav_signing.c ---- */
int mav_signing_on_setup(mav_adapter_t *self, const mavlink_message_t *msg, int wired);
void mav_signing_tick(mav_adapter_t *self);

/* ---- mav_command.c ---- */
int mav_command_on_long(mav_adapter_t *self, const mavlink_message_t *msg, fw_params_t *p, fw_state_t state,
                        mav_inbox_t *inbox);
int mav_command_on_int(mav_adapter_t *self, const mavlink_message_t *msg, fw_params_t *p, fw_state_t state,
                       mav_inbox_t *inbox);

/* ---- mav_interval.c: the MAV_RESULT of a SET_MESSAGE_INTERVAL; the MESSAGE_INTERVAL reply ---- */
uint8_t mav_interval_set(fw_params_t *p, uint32_t msgid, float interval_us);
void mav_interval_send(mav_adapter_t *self, const fw_params_t *p, uint32_t msgid);

/* ---- mav_version.c ---- */
void mav_version_send(mav_adapter_t *self);

/* ---- mav_param.c ---- */
void mav_param_init(mav_adapter_t *self);
int mav_param_on_set(mav_adapter_t *self, const mavlink_message_t *msg, fw_params_t *p);
int mav_param_on_request_read(mav_adapter_t *self, const mavlink_message_t *msg, const fw_params_t *p);
int mav_param_on_request_list(mav_adapter_t *self, const mavlink_message_t *msg);
void mav_param_tick(mav_adapter_t *self, const fw_params_t *p);

/* ---- mav_mission.c, mav_ftp.c: protocols not spoken, refused at once ---- */
int mav_mission_on_request(mav_adapter_t *self, const mavlink_message_t *msg);
int mav_ftp_on_request(mav_adapter_t *self, const mavlink_message_t *msg);

/* ---- mav_offboard.c ---- */
int mav_offboard_on_setpoint(mav_adapter_t *self, const mavlink_message_t *msg, mav_inbox_t *inbox);
int mav_offboard_on_mocap(const mavlink_message_t *msg, mav_inbox_t *inbox);

/* ---- mav_telemetry.c ---- */
void mav_telemetry_init(mav_adapter_t *self);
void mav_telemetry_tick(mav_adapter_t *self, const fw_params_t *p, const mav_telemetry_t *tel);
void mav_telemetry_send_extended_state(mav_adapter_t *self, fw_state_t state);
void mav_telemetry_request_heartbeat(mav_adapter_t *self);    /* sent at the next tick */
void mav_telemetry_request_sys_status(mav_adapter_t *self);   /* due at the next tick */

#endif
