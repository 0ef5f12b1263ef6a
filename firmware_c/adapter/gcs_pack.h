/* The base station's side in C tests and benches: pack a message struct into a v2 frame
 * from system 255, component 190, with the caller's own status (own sequence numbers),
 * the same way the firmware's adapter packs (no mavlink channel globals). */
#ifndef GCS_PACK_H
#define GCS_PACK_H
#include <stdint.h>
#include <common/mavlink.h>
#include <string.h>

static inline int gcs_pack(mavlink_status_t *st, uint32_t id, const void *p, uint8_t len, uint8_t min_len,
                           uint8_t crc, uint8_t *buf)
{
    mavlink_message_t msg;
    memcpy(_MAV_PAYLOAD_NON_CONST(&msg), p, len);
    msg.msgid = id;
    mavlink_finalize_message_buffer(&msg, 255, 190, st, min_len, len, crc);
    return mavlink_msg_to_send_buffer(buf, &msg);
}

#define PACK(st, NAME, p, buf) gcs_pack(st, MAVLINK_MSG_ID_##NAME, p, MAVLINK_MSG_ID_##NAME##_LEN, \
                                        MAVLINK_MSG_ID_##NAME##_MIN_LEN, MAVLINK_MSG_ID_##NAME##_CRC, buf)

#endif
