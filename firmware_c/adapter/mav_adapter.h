/*
 * MAVLink v2 adapter: bytes in, events for the vehicle out; telemetry and replies in.
 * The only place of the firmware where NED/FRD appears (docs/conventions.md).
 *
 * Every piece of MAVLink state (parser buffer, parser status, tx sequence) lives in
 * mav_adapter_t: the generated mavlink_parse_char / *_pack / *_send keep a static
 * status per channel shared by every vehicle in a process, so none of them is used.
 */
#ifndef MAV_ADAPTER_H
#define MAV_ADAPTER_H
#include <stdint.h>
#include <common/mavlink.h>
#include "params.h"
#include "setpoint.h"
#include "failsafe.h"

#define FW_COMPID 1              /* the vehicle is component 1 (DESIGN.md) */
#define FW_TX_CAP 1024           /* [bytes] outgoing buffer; frames are dropped whole */
#define FW_RX_RAW_CAP (MAVLINK_MAX_PACKET_LEN + 1)   /* [bytes] the frame being parsed, kept to re-scan */

typedef struct {
    int arm, disarm, terminate;  /* COMMAND_LONG requests since the last tick */
    int has_setpoint;            /* a valid setpoint arrived (latest wins) */
    setpoint_t setpoint;
    int has_mocap;
    quat_t q_mocap;              /* body FLU -> world ENU */
    int has_mocap_pos;
    vec3_t p_mocap;              /* [m] world ENU, of the same sample */
} mav_inbox_t;

typedef struct {
    uint8_t sysid;
    mavlink_message_t rx_msg;    /* parser buffers owned by this vehicle */
    mavlink_status_t rx_status;
    mavlink_status_t tx_status;  /* own tx sequence numbers */
    uint8_t rx_raw[FW_RX_RAW_CAP];   /* bytes of the frame being parsed, from its start byte */
    uint16_t rx_raw_len;
    uint8_t rx_queue[2 * FW_RX_RAW_CAP];   /* bytes to parse again after a bad frame */
    uint32_t rx_resync;          /* bad frames re-scanned from the byte after their start */
    uint8_t tx[FW_TX_CAP];       /* ring buffer */
    uint16_t tx_head, tx_len;
    int param_list_next;         /* next index of a PARAM_REQUEST_LIST reply, -1 idle */
    uint32_t att_phase, sys_phase, hb_phase;   /* telemetry decimation accumulators */
    int hb_state;                              /* state in the last HEARTBEAT sent, -1 none */
    int sys_breached;                          /* fence breach as last seen by the SYS_STATUS stream */
    float thrust_norm;           /* kept for setpoints that ignore thrust */
    uint32_t rx_frames, rx_bad_crc, rx_dropped, rx_ignored;
    uint32_t rx_bad_signature;   /* unsigned, badly signed or replayed frames refused (key set) */
    int signing_on;              /* a key is set: sign every frame out, accept only signed frames in */
    uint32_t sign_carry;         /* remainder of the timestamp's advance per tick */
    int rx_wired;                /* the bytes being parsed came over the wire (UART), not the radio */
    mavlink_signing_t signing;   /* MAVLink 2 signing: the key, the link id, our timestamp */
    mavlink_signing_streams_t signing_streams;   /* last timestamp seen per sender (replays) */
    uint32_t setpoints_accepted, setpoints_rejected, tx_overflow;
} mav_adapter_t;

/* what the telemetry reports, in the core's frames */
typedef struct {
    fw_state_t state;
    quat_t q;                    /* body FLU -> world ENU */
    vec3_t rates;                /* [rad/s] FLU */
    uint32_t ticks;
    uint32_t mixer_clipped;
    float battery_v;             /* [V] terminal voltage, NaN: not measured */
    float battery_a;             /* [A] current, NaN: not measured */
    int fence_enabled;           /* the geofence is on (GF_ENABLE) */
    int fence_breached;          /* the latest mocap position is beyond it: setpoints ignored */
} mav_telemetry_t;

void mav_adapter_init(mav_adapter_t *self, uint8_t sysid);
/* Parse bytes of the radio as a byte stream (a radio on a UART); a frame found bad (CRC,
 * header) is re-scanned from the byte after its start byte, so a header announcing more
 * bytes than came swallows nothing that follows (bounded: each byte is parsed at most about
 * three times). Fills the inbox (which the caller clears once per tick) and queues
 * replies (COMMAND_ACK, PARAM_VALUE). state decides the ACK of an arm request. */
int mav_adapter_rx(mav_adapter_t *self, fw_params_t *params, fw_state_t state,
                   const uint8_t *bytes, int len, mav_inbox_t *inbox);
/* The same for the bytes of a wire (the bench's UART or USB, a byte stream): the only path
 * on which SETUP_SIGNING (installing or removing the signing key) is taken. */
int mav_adapter_rx_wired(mav_adapter_t *self, fw_params_t *params, fw_state_t state,
                         const uint8_t *bytes, int len, mav_inbox_t *inbox);
/* The same for one radio packet or datagram, parsed as a unit: the parser starts afresh,
 * and a frame the packet's end cuts is dropped (counted in rx_dropped), its bytes after the
 * start byte re-scanned for the frames it swallowed. */
int mav_adapter_rx_packet(mav_adapter_t *self, fw_params_t *params, fw_state_t state,
                          const uint8_t *bytes, int len, mav_inbox_t *inbox);
/* Once per tick: decimated HEARTBEAT / ATTITUDE_QUATERNION / SYS_STATUS, pending params. */
void mav_adapter_tick(mav_adapter_t *self, const fw_params_t *params, const mav_telemetry_t *tel);
int mav_adapter_tx(mav_adapter_t *self, uint8_t *buf, int cap);
/* Set the MAVLink 2 signing key (32 bytes) and the timestamp to start from (units of 10 us
 * since 2015-01-01, at least the last one used: the library refuses a timestamp that goes
 * back); from then on every frame sent is signed and only frames signed with this key, and
 * newer than the sender's last, are accepted.  The key is kept across mav_adapter_init only
 * by the caller. */
void mav_adapter_set_key(mav_adapter_t *self, const uint8_t key[32], uint64_t timestamp);

/* frame conversions, exposed for tests */
quat_t mav_q_ned_to_enu(quat_t q_ned_frd);
quat_t mav_q_enu_to_ned(quat_t q_enu_flu);
vec3_t mav_frd_flu(vec3_t v);   /* FRD <-> FLU body vectors (its own inverse) */

#endif
