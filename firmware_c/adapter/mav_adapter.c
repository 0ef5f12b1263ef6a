/*
 * MAVLink adapter, see mav_adapter.h.
 *
 * Frames (docs/conventions.md): R_ned_frd = T R_enu_flu F with T = [[0,1,0],[1,0,0],[0,0,-1]]
 * (180 deg about (1,1,0)/sqrt 2, quaternion (0, s, s, 0), s = 1/sqrt 2) and F = diag(1,-1,-1)
 * (180 deg about x, quaternion (0,1,0,0)). Both are their own inverse, so
 * q_ned = q_T (x) q_enu (x) q_F and q_enu = q_T (x) q_ned (x) q_F (the two sign flips of
 * the inverses cancel). Body vectors FRD <-> FLU: (x, -y, -z).
 *
 * Departures from the paper: the paper's radio protocol is custom and carries the
 * attitude gains in every command (3.3); here MAVLink SET_ATTITUDE_TARGET carries
 * attitude, body rates and thrust, and gains are parameters (PARAM_SET).
 *
 * Counters: rx_frames = good CRC frames addressed to this vehicle (or broadcast) of a
 * handled type; rx_bad_crc = CRC failures of known messages; rx_dropped = what was
 * malformed: headers the parser refuses, frames cut by a packet's end, signed frames without
 * a key; rx_ignored = well-formed frames not for us or of a type not handled here, and frames
 * of an id this dialect does not know (their CRC cannot be checked); rx_resync = bad frames whose bytes were parsed again from the byte after
 * their start byte (a bad length or CRC loses only the bad frame).
 */
#include "mav_adapter.h"
#include "fw_config.h"
#include "battery.h"
#include <math.h>
#include <stddef.h>
#include <stdbool.h>
#include <string.h>

#define HALF_SQRT2 0.70710678f
/* AUTOPILOT_VERSION.flight_sw_version: major, minor, patch, type (microswarm 0.1.0, dev) */
#define FW_VERSION_WORD ((0u << 24) | (1u << 16) | (0u << 8) | (uint32_t)FIRMWARE_VERSION_TYPE_DEV)
#define PHASE_FULL ((uint32_t)FW_RATE_HZ * 1000u)   /* telemetry phase, in mHz ticks */

/* the generated headers' own constants, so the payload layout is theirs */
#define MAV_SEND(self, NAME, pkt) \
    send_payload((self), MAVLINK_MSG_ID_##NAME, (pkt), MAVLINK_MSG_ID_##NAME##_LEN, \
                 MAVLINK_MSG_ID_##NAME##_MIN_LEN, MAVLINK_MSG_ID_##NAME##_CRC)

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
    self->param_list_next = -1;
    self->att_phase = self->sys_phase = self->hb_phase = PHASE_FULL;
    self->hb_state = -1;
}

/* ---- tx ---- */

static void tx_push(mav_adapter_t *self, const uint8_t *buf, uint16_t n)
{
    uint16_t i;
    if ((uint32_t)self->tx_len + n > FW_TX_CAP) {
        self->tx_overflow += n;      /* whole frame dropped: the stream stays parseable */
        return;
    }
    for (i = 0; i < n; i++) {
        self->tx[(self->tx_head + self->tx_len + i) % FW_TX_CAP] = buf[i];
    }
    self->tx_len = (uint16_t)(self->tx_len + n);
}

static void send_payload(mav_adapter_t *self, uint32_t msgid, const void *payload,
                         uint8_t len, uint8_t min_len, uint8_t crc_extra)
{
    mavlink_message_t msg;
    uint8_t buf[MAVLINK_MAX_PACKET_LEN];
    uint16_t n;
    /* the message structs are the little-endian wire layout (as the generated
     * MAVLINK_NEED_BYTE_SWAP = 0 path does): copy, then finalize with our status */
    memcpy(_MAV_PAYLOAD_NON_CONST(&msg), payload, len);
    msg.msgid = msgid;
    mavlink_finalize_message_buffer(&msg, self->sysid, FW_COMPID, &self->tx_status,
                                    min_len, len, crc_extra);
    n = mavlink_msg_to_send_buffer(buf, &msg);
    tx_push(self, buf, n);
}

int mav_adapter_tx(mav_adapter_t *self, uint8_t *buf, int cap)
{
    int n = cap < (int)self->tx_len ? cap : (int)self->tx_len;
    int i;
    for (i = 0; i < n; i++) {
        buf[i] = self->tx[(self->tx_head + i) % FW_TX_CAP];
    }
    self->tx_head = (uint16_t)((self->tx_head + n) % FW_TX_CAP);
    self->tx_len = (uint16_t)(self->tx_len - n);
    return n;
}

static void send_param(mav_adapter_t *self, const fw_params_t *p, int index)
{
    mavlink_param_value_t pv;
    const char *name = params_name(index);
    memset(&pv, 0, sizeof pv);
    /* table names have at most 16 chars; MAVLink drops the 0 at exactly 16 */
    memcpy(pv.param_id, name, strlen(name) < sizeof pv.param_id ? strlen(name) : sizeof pv.param_id);
    pv.param_value = params_get(p, index);
    pv.param_type = MAV_PARAM_TYPE_REAL32;
    pv.param_count = (uint16_t)params_count();
    pv.param_index = (uint16_t)index;
    MAV_SEND(self, PARAM_VALUE, &pv);
}

static void send_ack(mav_adapter_t *self, const mavlink_message_t *req, uint16_t cmd,
                     uint8_t result)
{
    mavlink_command_ack_t ack;
    memset(&ack, 0, sizeof ack);
    ack.command = cmd;
    ack.result = result;
    ack.target_system = req->sysid;
    ack.target_component = req->compid;
    MAV_SEND(self, COMMAND_ACK, &ack);
}

/* ---- rx handlers; each returns 1 if the frame was for us and handled ---- */

static int for_us(const mav_adapter_t *self, uint8_t target, int allow_broadcast)
{
    return target == self->sysid || (allow_broadcast && target == 0);
}

static int on_setpoint(mav_adapter_t *self, const mavlink_message_t *msg, mav_inbox_t *inbox)
{
    mavlink_set_attitude_target_t m;
    setpoint_t sp;
    quat_t q_ned;
    uint8_t mask;
    mavlink_msg_set_attitude_target_decode(msg, &m);
    if (!for_us(self, m.target_system, 0)) {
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

static void send_autopilot_version(mav_adapter_t *self)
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

static void send_extended_state(mav_adapter_t *self, fw_state_t state)
{
    mavlink_extended_sys_state_t e;
    memset(&e, 0, sizeof e);
    e.vtol_state = MAV_VTOL_STATE_UNDEFINED;
    e.landed_state = (state == FW_STATE_FLYING || state == FW_STATE_FAILSAFE) ? MAV_LANDED_STATE_IN_AIR
                                                                              : MAV_LANDED_STATE_ON_GROUND;
    MAV_SEND(self, EXTENDED_SYS_STATE, &e);
}

/* SET_MESSAGE_INTERVAL / GET: the streams whose rate is a parameter (or fixed) */
static int stream_param(uint32_t msgid)
{
    switch (msgid) {
    case MAVLINK_MSG_ID_ATTITUDE_QUATERNION: return params_index("TEL_ATT_HZ");
    case MAVLINK_MSG_ID_SYS_STATUS: return params_index("TEL_SYS_HZ");
    default: return -1;
    }
}

static uint8_t set_interval(fw_params_t *p, uint32_t msgid, float interval_us)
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

static void send_interval(mav_adapter_t *self, const fw_params_t *p, uint32_t msgid)
{
    mavlink_message_interval_t mi;
    int i = stream_param(msgid);
    float hz = i >= 0 ? params_get(p, i) : msgid == MAVLINK_MSG_ID_HEARTBEAT ? (float)FW_HEARTBEAT_HZ : 0.0f;
    memset(&mi, 0, sizeof mi);
    mi.message_id = (uint16_t)msgid;
    mi.interval_us = hz > 0.0f ? (int32_t)(1e6f / hz) : (i >= 0 || msgid == MAVLINK_MSG_ID_HEARTBEAT ? -1 : 0);
    MAV_SEND(self, MESSAGE_INTERVAL, &mi);
}

/* COMMAND_LONG and COMMAND_INT alike: every command gets its COMMAND_ACK */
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
            self->hb_state = -1;                        /* sent at the next tick */
        } else if (id == MAVLINK_MSG_ID_SYS_STATUS) {
            self->sys_phase = PHASE_FULL;               /* due at the next tick */
        } else {
            result = MAV_RESULT_UNSUPPORTED;
        }
    } else if (command == MAV_CMD_SET_MESSAGE_INTERVAL && isfinite(param1)) {
        result = set_interval(p, (uint32_t)param1, param2);
    } else if (command == MAV_CMD_GET_MESSAGE_INTERVAL && isfinite(param1)) {
        result = MAV_RESULT_ACCEPTED;
        interval = (int)param1;
    }
    send_ack(self, msg, command, result);
    if (version) {
        send_autopilot_version(self);
    }
    if (extended) {
        send_extended_state(self, state);
    }
    if (interval >= 0) {
        send_interval(self, p, (uint32_t)interval);
    }
}

static int on_command(mav_adapter_t *self, const mavlink_message_t *msg, fw_params_t *p, fw_state_t state,
                      mav_inbox_t *inbox)
{
    mavlink_command_long_t m;
    mavlink_msg_command_long_decode(msg, &m);
    if (!for_us(self, m.target_system, 1)) {
        return 0;
    }
    on_any_command(self, msg, m.command, m.param1, m.param2, p, state, inbox);
    return 1;
}

static int on_command_int(mav_adapter_t *self, const mavlink_message_t *msg, fw_params_t *p, fw_state_t state,
                          mav_inbox_t *inbox)
{
    mavlink_command_int_t m;
    mavlink_msg_command_int_decode(msg, &m);
    if (!for_us(self, m.target_system, 1)) {
        return 0;
    }
    on_any_command(self, msg, m.command, m.param1, m.param2, p, state, inbox);
    return 1;
}

/* missions: none here; every request of the protocol gets a prompt MISSION_ACK refusal */
static int on_mission(mav_adapter_t *self, const mavlink_message_t *msg, uint8_t target, uint8_t mission_type)
{
    mavlink_mission_ack_t a;
    if (!for_us(self, target, 0)) {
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

/* MAVLink FTP: not spoken; every request gets a NAK (UnknownCommand) at once */
#define FTP_OPCODE_NAK 129
#define FTP_ERR_UNKNOWN_COMMAND 7
static int on_ftp(mav_adapter_t *self, const mavlink_message_t *msg)
{
    mavlink_file_transfer_protocol_t in, out;
    uint16_t seq;
    mavlink_msg_file_transfer_protocol_decode(msg, &in);
    if (!for_us(self, in.target_system, 1) || in.payload[3] == FTP_OPCODE_NAK || in.payload[3] == 128) {
        return 0;                    /* not ours, or an ACK/NAK (never answered) */
    }
    memset(&out, 0, sizeof out);
    out.target_system = msg->sysid;
    out.target_component = msg->compid;
    seq = (uint16_t)(in.payload[0] | (in.payload[1] << 8));
    seq = (uint16_t)(seq + 1u);
    out.payload[0] = (uint8_t)(seq & 0xFFu);
    out.payload[1] = (uint8_t)(seq >> 8);
    out.payload[2] = in.payload[2];           /* session */
    out.payload[3] = FTP_OPCODE_NAK;
    out.payload[4] = 1;                       /* size: the error code */
    out.payload[5] = in.payload[3];           /* the opcode refused */
    out.payload[12] = FTP_ERR_UNKNOWN_COMMAND;
    MAV_SEND(self, FILE_TRANSFER_PROTOCOL, &out);
    return 1;
}

static void send_param_error(mav_adapter_t *self, const mavlink_message_t *req, const char *id16, uint8_t error)
{
    mavlink_param_error_t e;
    memset(&e, 0, sizeof e);
    e.target_system = req->sysid;
    e.target_component = req->compid;
    e.param_index = -1;
    memcpy(e.param_id, id16, sizeof e.param_id);
    e.error = error;
    MAV_SEND(self, PARAM_ERROR, &e);
}

static int on_param_set(mav_adapter_t *self, const mavlink_message_t *msg, fw_params_t *p)
{
    mavlink_param_set_t m;
    int i, rc;
    mavlink_msg_param_set_decode(msg, &m);
    if (!for_us(self, m.target_system, 1)) {
        return 0;
    }
    i = params_index(m.param_id);
    if (i < 0) {
        send_param_error(self, msg, m.param_id, MAV_PARAM_ERROR_DOES_NOT_EXIST);
        return 1;
    }
    rc = params_set(p, i, m.param_value);
    if (rc != 0) {           /* refused: say why, then the value still in force */
        send_param_error(self, msg, m.param_id, rc == -1 ? MAV_PARAM_ERROR_READ_ONLY : MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE);
    }
    send_param(self, p, i);
    return 1;
}

static int on_param_read(mav_adapter_t *self, const mavlink_message_t *msg, const fw_params_t *p)
{
    mavlink_param_request_read_t m;
    int i;
    mavlink_msg_param_request_read_decode(msg, &m);
    if (!for_us(self, m.target_system, 1)) {
        return 0;
    }
    i = m.param_index >= 0 ? m.param_index : params_index(m.param_id);
    if (i >= 0 && i < params_count()) {
        send_param(self, p, i);
    } else {
        send_param_error(self, msg, m.param_id, MAV_PARAM_ERROR_DOES_NOT_EXIST);   /* not left to time out */
    }
    return 1;
}

static int on_param_list(mav_adapter_t *self, const mavlink_message_t *msg)
{
    mavlink_param_request_list_t m;
    mavlink_msg_param_request_list_decode(msg, &m);
    if (!for_us(self, m.target_system, 1)) {
        return 0;
    }
    self->param_list_next = 0;   /* sent over the next ticks, as the tx buffer allows */
    return 1;
}

static int on_mocap(const mavlink_message_t *msg, mav_inbox_t *inbox)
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

static int on_setup_signing(mav_adapter_t *self, const mavlink_message_t *msg, int wired)
{
    mavlink_setup_signing_t m;
    int i, zero = 1;
    if (!wired) {
        return 0;                  /* keys travel over the wire only: dropped, counted */
    }
    mavlink_msg_setup_signing_decode(msg, &m);
    if (m.target_system != self->sysid) {
        return 0;
    }
    for (i = 0; i < 32; i++) {
        zero &= m.secret_key[i] == 0;
    }
    if (zero) {                    /* MAVLink's convention: an all-zero key turns signing off */
        self->signing_on = 0;
        self->rx_status.signing = 0;
        self->rx_status.signing_streams = 0;
        self->tx_status.signing = 0;
        self->tx_status.signing_streams = 0;
        return 1;
    }
    mav_adapter_set_key(self, m.secret_key, m.initial_timestamp);
    return 1;
}

static int dispatch(mav_adapter_t *self, const mavlink_message_t *msg, fw_params_t *p,
                    fw_state_t state, mav_inbox_t *inbox, int wired)
{
    switch (msg->msgid) {
    case MAVLINK_MSG_ID_SETUP_SIGNING: return on_setup_signing(self, msg, wired);
    case MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: return on_setpoint(self, msg, inbox);
    case MAVLINK_MSG_ID_COMMAND_LONG: return on_command(self, msg, p, state, inbox);
    case MAVLINK_MSG_ID_COMMAND_INT: return on_command_int(self, msg, p, state, inbox);
    case MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
        return on_mission(self, msg, mavlink_msg_mission_request_list_get_target_system(msg),
                          mavlink_msg_mission_request_list_get_mission_type(msg));
    case MAVLINK_MSG_ID_MISSION_COUNT:
        return on_mission(self, msg, mavlink_msg_mission_count_get_target_system(msg),
                          mavlink_msg_mission_count_get_mission_type(msg));
    case MAVLINK_MSG_ID_MISSION_CLEAR_ALL:
        return on_mission(self, msg, mavlink_msg_mission_clear_all_get_target_system(msg),
                          mavlink_msg_mission_clear_all_get_mission_type(msg));
    case MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: return on_ftp(self, msg);
    case MAVLINK_MSG_ID_PARAM_SET: return on_param_set(self, msg, p);
    case MAVLINK_MSG_ID_PARAM_REQUEST_READ: return on_param_read(self, msg, p);
    case MAVLINK_MSG_ID_PARAM_REQUEST_LIST: return on_param_list(self, msg);
    case MAVLINK_MSG_ID_ATT_POS_MOCAP: return on_mocap(msg, inbox);
    case MAVLINK_MSG_ID_HEARTBEAT: return 1;   /* the base station's: accepted, nothing to do */
    default: return 0;
    }
}

static int handle(mav_adapter_t *self, uint8_t r, const mavlink_message_t *msg,
                  fw_params_t *params, fw_state_t state, mav_inbox_t *inbox, int wired)
{
    /* without a key a signed frame cannot be checked: dropped; with one, the parser has
     * checked the signature and the sender's timestamp (a replay is older) */
    if (r == MAVLINK_FRAMING_OK && (self->signing_on || !(msg->incompat_flags & MAVLINK_IFLAG_SIGNED))
        && dispatch(self, msg, params, state, inbox, wired)) {
        self->rx_frames++;
        return 1;
    }
    if (r == MAVLINK_FRAMING_BAD_CRC && mavlink_get_msg_entry(msg->msgid) != 0) {
        self->rx_bad_crc++;
    } else if (r == MAVLINK_FRAMING_BAD_SIGNATURE) {
        self->rx_bad_signature++;
    } else if (r == MAVLINK_FRAMING_OK || mavlink_get_msg_entry(msg->msgid) == 0) {
        self->rx_ignored++;          /* well formed (or of a dialect we do not know): not a drop */
    } else {
        self->rx_dropped++;
    }
    return 0;
}

/* Put the bytes of the frame just found bad, after its start byte, in front of the queue
 * (queue[*head..*n) is what is still to parse): the next start byte among them begins the
 * next frame. Returns 0, and re-scans nothing, once *budget is spent. */
static int rescan(mav_adapter_t *self, int *head, int *n, int *budget)
{
    int k = self->rx_raw_len > 0 ? self->rx_raw_len - 1 : 0;
    int rest = *n - *head;
    self->rx_raw_len = 0;
    if (k == 0 || k > *budget || k + rest > (int)sizeof self->rx_queue) {
        return 0;
    }
    *budget -= k;
    memmove(self->rx_queue + k, self->rx_queue + *head, (size_t)rest);
    memcpy(self->rx_queue, self->rx_raw + 1, (size_t)k);
    *head = 0;
    *n = k + rest;
    self->rx_resync++;
    return 1;
}

/* Parse the queue; a bad CRC or a header the parser refuses re-scans the frame's bytes. */
static int parse_queue(mav_adapter_t *self, fw_params_t *params, fw_state_t state, int n,
                       int *budget, mav_inbox_t *inbox, int wired)
{
    mavlink_message_t msg;
    int head = 0, frames = 0;
    while (head < n) {
        uint8_t c = self->rx_queue[head++];
        int was_idle = self->rx_status.parse_state <= MAVLINK_PARSE_STATE_IDLE;
        uint8_t r;
        if (was_idle) {
            self->rx_raw_len = 0;
        }
        if (self->rx_raw_len < FW_RX_RAW_CAP) {
            self->rx_raw[self->rx_raw_len++] = c;
        }
        r = mavlink_frame_char_buffer(&self->rx_msg, &self->rx_status, c, &msg, 0);
        if (r == MAVLINK_FRAMING_INCOMPLETE) {
            if (!was_idle && self->rx_status.parse_state <= MAVLINK_PARSE_STATE_IDLE) {
                self->rx_dropped++;      /* header refused (length, incompatibility flags) */
                rescan(self, &head, &n, budget);
            }
            continue;
        }
        frames += handle(self, r, &msg, params, state, inbox, wired);
        if (r == MAVLINK_FRAMING_BAD_CRC) {
            rescan(self, &head, &n, budget);
        }
    }
    return frames;
}

static int rx_bytes(mav_adapter_t *self, fw_params_t *params, fw_state_t state,
                    const uint8_t *bytes, int len, mav_inbox_t *inbox, int wired)
{
    /* re-scans cost at most len + one frame: a stream of nested bad headers cannot make
     * the parser's work per byte grow with the frame length */
    int budget = len + FW_RX_RAW_CAP, frames = 0, i = 0;
    self->rx_wired = wired;
    while (i < len) {
        int chunk = len - i < FW_RX_RAW_CAP ? len - i : FW_RX_RAW_CAP;
        memcpy(self->rx_queue, bytes + i, (size_t)chunk);
        frames += parse_queue(self, params, state, chunk, &budget, inbox, wired);
        i += chunk;
    }
    return frames;
}

int mav_adapter_rx(mav_adapter_t *self, fw_params_t *params, fw_state_t state,
                   const uint8_t *bytes, int len, mav_inbox_t *inbox)
{
    return rx_bytes(self, params, state, bytes, len, inbox, 0);
}

int mav_adapter_rx_wired(mav_adapter_t *self, fw_params_t *params, fw_state_t state,
                         const uint8_t *bytes, int len, mav_inbox_t *inbox)
{
    return rx_bytes(self, params, state, bytes, len, inbox, 1);
}

/* the only unsigned frame a signing vehicle accepts: SETUP_SIGNING over the wire (a key
 * can be replaced or removed on the bench, never over the radio) */
static bool accept_unsigned(const mavlink_status_t *status, uint32_t msgid)
{
    const mav_adapter_t *self = (const mav_adapter_t *)(const void *)
        ((const char *)status - offsetof(mav_adapter_t, rx_status));
    return msgid == MAVLINK_MSG_ID_SETUP_SIGNING && self->rx_wired;
}

void mav_adapter_set_key(mav_adapter_t *self, const uint8_t key[32], uint64_t timestamp)
{
    memcpy(self->signing.secret_key, key, 32);
    self->signing.link_id = 0;
    self->signing.flags = MAVLINK_SIGNING_FLAG_SIGN_OUTGOING;
    if (timestamp > self->signing.timestamp) {
        self->signing.timestamp = timestamp;
    }
    self->signing.accept_unsigned_callback = accept_unsigned;   /* only SETUP_SIGNING, only wired */
    memset(&self->signing_streams, 0, sizeof self->signing_streams);
    self->rx_status.signing = &self->signing;
    self->rx_status.signing_streams = &self->signing_streams;
    self->tx_status.signing = &self->signing;
    self->tx_status.signing_streams = &self->signing_streams;
    self->signing_on = 1;
}

static void parser_reset(mav_adapter_t *self)
{
    self->rx_status.parse_state = MAVLINK_PARSE_STATE_IDLE;
    self->rx_status.packet_idx = 0;
}

int mav_adapter_rx_packet(mav_adapter_t *self, fw_params_t *params, fw_state_t state,
                          const uint8_t *bytes, int len, mav_inbox_t *inbox)
{
    int frames, budget = len + FW_RX_RAW_CAP;
    /* a radio packet (or a datagram) is a unit: a frame never spans two, so whatever an
     * earlier packet left half-parsed (a header announcing 255 bytes that never came) is
     * dropped here, and cannot swallow the frames of this one */
    if (self->rx_status.parse_state > MAVLINK_PARSE_STATE_IDLE) {
        self->rx_dropped++;
    }
    parser_reset(self);
    self->rx_raw_len = 0;
    frames = rx_bytes(self, params, state, bytes, len, inbox, 0);
    /* a frame cut by the packet's end: dropped, and the bytes it swallowed parsed again */
    while (self->rx_status.parse_state > MAVLINK_PARSE_STATE_IDLE) {
        int head = 0, n = 0;
        self->rx_dropped++;
        parser_reset(self);
        if (!rescan(self, &head, &n, &budget)) {
            break;
        }
        frames += parse_queue(self, params, state, n, &budget, inbox, 0);
    }
    parser_reset(self);
    return frames;
}

/* ---- telemetry ---- */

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
    static const uint8_t status_of[5] = {
        MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL,
        MAV_STATE_FLIGHT_TERMINATION
    };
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

void mav_adapter_tick(mav_adapter_t *self, const fw_params_t *params, const mav_telemetry_t *tel)
{
    uint32_t time_ms = (uint32_t)(((uint64_t)tel->ticks * 1000u) / FW_RATE_HZ);
    if (self->signing_on) {
        /* the signing timestamp keeps time with the tick (10 us units: 100000 / FW_RATE_HZ
         * per tick, the remainder carried), not only with the frames sent: a receiver
         * refuses frames older than a minute behind its own clock */
        self->sign_carry += 100000u;
        self->signing.timestamp += self->sign_carry / FW_RATE_HZ;
        self->sign_carry %= FW_RATE_HZ;
    }
    /* 1 Hz, and at once on every state change, so the base station sees each transition
     * (armed, failsafe, disarmed) within a tick rather than within a second */
    if (due(&self->hb_phase, (float)FW_HEARTBEAT_HZ) || (int)tel->state != self->hb_state) {
        send_heartbeat(self, tel->state);
        send_extended_state(self, tel->state);       /* landed state, with every heartbeat */
        self->hb_state = (int)tel->state;
    }
    if (due(&self->att_phase, params->tel_att_hz)) {
        mavlink_attitude_quaternion_t a;
        quat_t q = mav_q_enu_to_ned(tel->q);
        vec3_t w = mav_frd_flu(tel->rates);
        memset(&a, 0, sizeof a);
        a.time_boot_ms = time_ms;
        a.q1 = q.w; a.q2 = q.x; a.q3 = q.y; a.q4 = q.z;
        a.rollspeed = w.x; a.pitchspeed = w.y; a.yawspeed = w.z;
        MAV_SEND(self, ATTITUDE_QUATERNION, &a);
    }
    if (tel->fence_breached != self->sys_breached) {
        self->sys_phase = PHASE_FULL;                /* a breach, or its end: SYS_STATUS at once */
        self->sys_breached = tel->fence_breached;
    }
    if (due(&self->sys_phase, params->tel_sys_hz)) {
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
    /* one PARAM_VALUE per tick while a list is pending and there is room for it */
    if (self->param_list_next >= 0
        && (uint32_t)self->tx_len + MAVLINK_NUM_NON_PAYLOAD_BYTES + MAVLINK_MSG_ID_PARAM_VALUE_LEN <= FW_TX_CAP) {
        send_param(self, params, self->param_list_next);
        self->param_list_next++;
        if (self->param_list_next >= params_count()) {
            self->param_list_next = -1;
        }
    }
}
