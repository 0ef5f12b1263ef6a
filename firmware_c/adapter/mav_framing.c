/*
 * Frames in and out (mav_protocols.h): the parser and its re-scan, the three rx paths of
 * mav_adapter.h, the tx ring and mav_send, the one packer (which signs when a key is set).
 * Owns rx_msg, rx_status and tx_status (but their signing pointers: mav_signing.c),
 * rx_raw, rx_raw_len, rx_queue, rx_wired, tx, tx_head, tx_len and the counters below.
 * Only this file calls mavgen's parser and packer: their tables (the CRC table, 2,520 B, a
 * static inside an inline function, and the SHA-256 constants) are copied into every file
 * that calls them, and the Cortex-M3 has 64 KiB of flash.
 *
 * Counters: rx_frames = good CRC frames addressed to this vehicle (or broadcast) of a
 * handled type; rx_bad_crc = CRC failures of known messages; rx_dropped = what was
 * malformed: headers the parser refuses, frames cut by a packet's end, signed frames without
 * a key; rx_ignored = well-formed frames not for us or of a type not handled here, and frames
 * of an id this dialect does not know (their CRC cannot be checked); rx_bad_signature =
 * frames the parser's signature check refused (key set); rx_resync = bad frames whose bytes
 * were parsed again from the byte after their start byte (a bad length or CRC loses only the
 * bad frame); tx_overflow = bytes of frames dropped whole for want of room.
 */
#include "mav_protocols.h"
#include <string.h>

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

void mav_send(mav_adapter_t *self, uint32_t msgid, const void *payload, uint8_t len, uint8_t min_len,
              uint8_t crc_extra)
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

/* ---- rx ---- */

static int handle(mav_adapter_t *self, uint8_t r, const mavlink_message_t *msg,
                  fw_params_t *params, fw_state_t state, mav_inbox_t *inbox, int wired)
{
    /* without a key a signed frame cannot be checked: dropped; with one, the parser has
     * checked the signature and the sender's timestamp (a replay is older) */
    if (r == MAVLINK_FRAMING_OK && (self->signing_on || !(msg->incompat_flags & MAVLINK_IFLAG_SIGNED))
        && mav_dispatch(self, msg, params, state, inbox, wired)) {
        self->rx_frames++;
        return 1;
    }
    /* a bad frame is classified by the parser's own buffer: the parser reports a signed
     * frame's bad CRC before it copies the frame out, so msg may hold an earlier frame */
    if (r == MAVLINK_FRAMING_BAD_CRC && mavlink_get_msg_entry(self->rx_msg.msgid) != 0) {
        self->rx_bad_crc++;
    } else if (r == MAVLINK_FRAMING_BAD_SIGNATURE) {
        self->rx_bad_signature++;
    } else if (r == MAVLINK_FRAMING_OK || mavlink_get_msg_entry(self->rx_msg.msgid) == 0) {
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

static void parser_reset(mav_adapter_t *self)
{
    self->rx_status.parse_state = MAVLINK_PARSE_STATE_IDLE;
    self->rx_status.packet_idx = 0;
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
            /* the re-scan starts from an idle parser: a signed frame's bad CRC comes before
             * its signature, which the parser would otherwise take from the re-scanned bytes */
            parser_reset(self);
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
