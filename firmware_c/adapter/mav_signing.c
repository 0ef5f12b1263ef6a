/*
 * MAVLink 2 signing (mav_protocols.h; PX4 mavlink_sign_control): the key, SETUP_SIGNING
 * over the wire, the signing clock. The checks themselves are mavgen's: the parser checks
 * every signed frame and its sender's timestamp, mav_send signs, through the signing
 * pointers this file sets in rx_status / tx_status. Owns signing_on, sign_carry, signing,
 * signing_streams and those pointers.
 */
#include "mav_protocols.h"
#include "fw_config.h"
#include <stddef.h>
#include <stdbool.h>
#include <string.h>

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

int mav_signing_on_setup(mav_adapter_t *self, const mavlink_message_t *msg, int wired)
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

void mav_signing_tick(mav_adapter_t *self)
{
    if (self->signing_on) {
        /* the signing timestamp keeps time with the tick (10 us units: 100000 / FW_RATE_HZ
         * per tick, the remainder carried), not only with the frames sent: a receiver
         * refuses frames older than a minute behind its own clock */
        self->sign_carry += 100000u;
        self->signing.timestamp += self->sign_carry / FW_RATE_HZ;
        self->sign_carry %= FW_RATE_HZ;
    }
}
