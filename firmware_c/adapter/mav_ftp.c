/*
 * MAVLink FTP (mav_protocols.h; PX4 mavlink_ftp), not spoken: every request gets a NAK
 * with UnknownCommand at once, so a ground station gives up instead of retrying; ACKs and
 * NAKs are never answered (two refusing peers would loop). Owns no field of mav_adapter_t.
 */
#include "mav_protocols.h"
#include <string.h>

/* the FTP payload (MAVLink FTP spec): seq 0-1, session 2, opcode 3, size 4, req_opcode 5,
 * ..., data from 12 */
#define FTP_OPCODE_ACK 128
#define FTP_OPCODE_NAK 129
#define FTP_ERR_UNKNOWN_COMMAND 7

int mav_ftp_on_request(mav_adapter_t *self, const mavlink_message_t *msg)
{
    mavlink_file_transfer_protocol_t in, out;
    uint16_t seq;
    mavlink_msg_file_transfer_protocol_decode(msg, &in);
    if (!mav_for_us(self, in.target_system, 1) || in.payload[3] == FTP_OPCODE_NAK
        || in.payload[3] == FTP_OPCODE_ACK) {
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
