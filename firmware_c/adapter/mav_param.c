/*
 * The parameter protocol (mav_protocols.h; PX4 mavlink_parameters): PARAM_SET,
 * PARAM_REQUEST_READ and PARAM_REQUEST_LIST over the table of core/params.c. Every request
 * is answered: PARAM_VALUE with the value in force, PARAM_ERROR first when a name is unknown
 * or a write refused; a list goes out one PARAM_VALUE per tick (mav_param_tick) while the tx
 * ring has room. Owns param_list_next.
 */
#include "mav_protocols.h"
#include <string.h>

void mav_param_init(mav_adapter_t *self)
{
    self->param_list_next = -1;          /* no list pending */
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

int mav_param_on_set(mav_adapter_t *self, const mavlink_message_t *msg, fw_params_t *p)
{
    mavlink_param_set_t m;
    int i, rc;
    mavlink_msg_param_set_decode(msg, &m);
    if (!mav_for_us(self, m.target_system, 1)) {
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

int mav_param_on_request_read(mav_adapter_t *self, const mavlink_message_t *msg, const fw_params_t *p)
{
    mavlink_param_request_read_t m;
    int i;
    mavlink_msg_param_request_read_decode(msg, &m);
    if (!mav_for_us(self, m.target_system, 1)) {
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

int mav_param_on_request_list(mav_adapter_t *self, const mavlink_message_t *msg)
{
    mavlink_param_request_list_t m;
    mavlink_msg_param_request_list_decode(msg, &m);
    if (!mav_for_us(self, m.target_system, 1)) {
        return 0;
    }
    self->param_list_next = 0;   /* sent over the next ticks, as the tx buffer allows */
    return 1;
}

void mav_param_tick(mav_adapter_t *self, const fw_params_t *p)
{
    /* one PARAM_VALUE per tick while a list is pending and there is room for it */
    if (self->param_list_next >= 0
        && (uint32_t)self->tx_len + MAVLINK_NUM_NON_PAYLOAD_BYTES + MAVLINK_MSG_ID_PARAM_VALUE_LEN <= FW_TX_CAP) {
        send_param(self, p, self->param_list_next);
        self->param_list_next++;
        if (self->param_list_next >= params_count()) {
            self->param_list_next = -1;
        }
    }
}
