/*
 * Batched host MAVLink codec, see batch_codec.h.
 *
 * Departures from pymavlink's robust parser (bridge/mavlink/telemetry.py), which this parser
 * otherwise follows frame for frame (tests/test_batch_codec.py compares the two):
 *  - a frame of a message id not in common.xml is counted (MSC_RX_UNKNOWN_ID) and not
 *    emitted; pymavlink returns it as MAVLink_unknown, CRC unchecked.
 *  - bytes outside frames are counted one by one (MSC_RX_BAD_BYTES); pymavlink returns
 *    one BAD_DATA per run of them. The runs' lengths add up to the same count.
 *  - a MAVLink 2 header with an incompat_flags bit other than "signed": mavgen's parser
 *    drops the three bytes read and looks for a start byte inside the rest; pymavlink
 *    drops the whole frame the header announces. This file does what pymavlink does
 *    (feed: rx_row_t.skip), so both find the same frames after it.
 *  - datagram mode (reset after each chunk) has no pymavlink counterpart but a new
 *    parser per datagram.
 * and from mavgen's own use: a signed frame with a bad CRC is reported by
 * mavlink_frame_char_buffer twice (at its CRC, then after its signature); counted once.
 *
 * A header announcing 255 payload bytes at the end of a datagram (a truncated or
 * corrupted frame): mavgen's state machine, like pymavlink's, waits for all 267 bytes
 * (10 + 255 + 2) and takes whatever arrives next as payload, so the valid frames of the
 * following datagrams are swallowed until the count is reached; the CRC then fails (one
 * bad CRC, or one unknown id), and scanning resumes at the next byte, usually inside a
 * swallowed frame, where a 0xFD in a payload can start the same again. It does not
 * last forever (one frame length at a time) but can lose several frames; with
 * datagrams != 0 the partial frame ends with its datagram.
 */
#include "batch_codec.h"
#include <common/mavlink.h>
#include <math.h>
#include <string.h>

/* the enum's frame sizes are mavgen's (header 10 + payload + CRC 2, + signature 13 for the
 * link stream's frames, which may be signed) */
typedef char msc_check_sat[MSC_SAT_FRAME_MAX == MAVLINK_NUM_NON_PAYLOAD_BYTES + MAVLINK_MSG_ID_SET_ATTITUDE_TARGET_LEN
                           + MAVLINK_SIGNATURE_BLOCK_LEN ? 1 : -1];
typedef char msc_check_ptl[MSC_PTL_FRAME_MAX == MAVLINK_NUM_NON_PAYLOAD_BYTES + MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED_LEN ? 1 : -1];
typedef char msc_check_apm[MSC_APM_FRAME_MAX == MAVLINK_NUM_NON_PAYLOAD_BYTES + MAVLINK_MSG_ID_ATT_POS_MOCAP_LEN
                           + MAVLINK_SIGNATURE_BLOCK_LEN ? 1 : -1];
typedef char msc_check_max[MSC_FRAME_MAX == MAVLINK_MAX_PACKET_LEN ? 1 : -1];

#define PT_NO_YAW (POSITION_TARGET_TYPEMASK_YAW_IGNORE | POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)

/* ---- tx ---- */

static int rows_valid(int n, int k, const int32_t *rows)
{
    int i;
    for (i = 0; i < k; i++) {
        if (rows[i] < 0 || rows[i] >= n) {
            return 0;
        }
    }
    return 1;
}

/* msg (finalised by a *_pack_status) appended at out + *used; returns its length */
static uint16_t emit(const mavlink_message_t *msg, uint8_t *out, size_t *used,
                     uint32_t *off, uint16_t *len)
{
    uint16_t n = mavlink_msg_to_send_buffer(out + *used, msg);
    *off = (uint32_t)*used;
    *len = n;
    *used += n;
    return n;
}

/* a status whose only state is the stream's next sequence number: MAVLink 2, unsigned */
static void stream_status(mavlink_status_t *st, uint8_t seq)
{
    memset(st, 0, sizeof *st);
    st->current_tx_seq = seq;
}

/* the same for row r's link stream, signed when the codec has a key: the row's own
 * timestamp (each vehicle checks only its own stream), advanced by the library */
static void link_status(const msc_tx_t *tx, int r, mavlink_status_t *st, mavlink_signing_t *sg)
{
    stream_status(st, tx->link_seq[r]);
    if (tx->key != NULL) {
        memset(sg, 0, sizeof *sg);
        memcpy(sg->secret_key, tx->key, sizeof sg->secret_key);
        sg->flags = MAVLINK_SIGNING_FLAG_SIGN_OUTGOING;
        sg->timestamp = tx->sign_ts[r];
        st->signing = sg;
    }
}

static void link_done(const msc_tx_t *tx, int r, const mavlink_status_t *st, const mavlink_signing_t *sg)
{
    tx->link_seq[r] = st->current_tx_seq;
    if (tx->key != NULL) {
        tx->sign_ts[r] = sg->timestamp;
    }
}

/* row r's setpoint, SET_ATTITUDE_TARGET on its link stream: q (4), w (3) FRD */
static void pack_setpoint_row(msc_tx_t *tx, int r, uint32_t time_boot_ms, const double *qi,
                              const double *wi, double thrust, uint8_t *out, size_t *used,
                              uint32_t *off, uint16_t *len)
{
    mavlink_message_t msg;
    mavlink_status_t st;
    mavlink_signing_t sg;
    float qf[4];
    qf[0] = (float)qi[0]; qf[1] = (float)qi[1]; qf[2] = (float)qi[2]; qf[3] = (float)qi[3];

    link_status(tx, r, &st, &sg);
    mavlink_msg_set_attitude_target_pack_status(
        tx->src_system, tx->link_component, &st, &msg, time_boot_ms, tx->sysid[r],
        MSC_TARGET_COMPONENT, 0, qf, (float)wi[0], (float)wi[1], (float)wi[2], (float)thrust);
    link_done(tx, r, &st, &sg);
    emit(&msg, out, used, off, len);
}

/* row r's log frame, POSITION_TARGET_LOCAL_NED of its reference on its log stream: p, v, a
 * (3) NED; yaw, yaw_rate NED, used unless mask says ignored */
static void pack_log_row(msc_tx_t *tx, int r, uint32_t time_boot_ms, const double *p, const double *v,
                         const double *a, uint16_t mask, double yaw, double yaw_rate,
                         uint8_t *out, size_t *used, uint32_t *off, uint16_t *len)
{
    mavlink_message_t msg;
    mavlink_status_t st;

    stream_status(&st, tx->log_seq[r]);
    mavlink_msg_position_target_local_ned_pack_status(
        tx->src_system, tx->log_component, &st, &msg, time_boot_ms, MAV_FRAME_LOCAL_NED, mask,
        (float)p[0], (float)p[1], (float)p[2], (float)v[0], (float)v[1], (float)v[2],
        (float)a[0], (float)a[1], (float)a[2], mask ? 0.0f : (float)yaw, mask ? 0.0f : (float)yaw_rate);
    tx->log_seq[r] = st.current_tx_seq;
    emit(&msg, out, used, off, len);
}

/* A control batch's rows and room checked (per_row bytes a row from out + start on): 0, or
 * the error it is. */
static long control_batch_error(const msc_tx_t *tx, int k, const int32_t *rows, size_t out_cap,
                                size_t start, size_t per_row)
{
    if (!rows_valid(tx->n, k, rows)) {
        return MSC_ERR_ROW;
    }
    if (k > 0 && (start > out_cap || (out_cap - start) / (size_t)k < per_row)) {
        return MSC_ERR_CAPACITY;
    }
    return 0;
}

long msc_pack_control(msc_tx_t *tx, int k, const int32_t *rows, uint32_t time_boot_ms,
                      const double *q, const double *rates, const double *thrust,
                      const double *pos, const double *vel, const double *acc,
                      const double *yaw, const double *yaw_rate,
                      uint8_t *out, size_t out_cap, uint32_t *off, uint16_t *len)
{
    /* the reference's yaw is logged when given; without it the fields say "ignored" */
    const uint16_t mask = (yaw != NULL && yaw_rate != NULL) ? 0 : PT_NO_YAW;
    size_t used = 0;
    int i;
    const long bad = control_batch_error(tx, k, rows, out_cap, 0, MSC_SAT_FRAME_MAX + MSC_PTL_FRAME_MAX);
    if (bad) {
        return bad;
    }
    for (i = 0; i < k; i++) {
        pack_setpoint_row(tx, rows[i], time_boot_ms, q + 4 * i, rates + 3 * i, thrust[i], out, &used,
                          &off[2 * i], &len[2 * i]);
        pack_log_row(tx, rows[i], time_boot_ms, pos + 3 * i, vel + 3 * i, acc + 3 * i, mask,
                     mask ? 0.0 : yaw[i], mask ? 0.0 : yaw_rate[i], out, &used, &off[2 * i + 1], &len[2 * i + 1]);
    }
    return (long)used;
}

/* numpy's x * -1.0: the negative, a NaN kept as it is (SSE returns the NaN operand) */
static double flip(double x)
{
    return isnan(x) ? x : -x;
}

/* enu_to_ned of one vector */
static void enu_ned(const double *e, double *n)
{
    n[0] = e[1];
    n[1] = e[0];
    n[2] = flip(e[2]);
}

/* enu_yaw_to_ned: np.mod(pi/2 - yaw + pi, 2 pi) - pi, np.mod as numpy's npy_divmod (the sign
 * of the divisor; +0 for a zero remainder) */
static double yaw_ned(double yaw)
{
    const double pi = 3.14159265358979323846;     /* the double nearest pi: numpy's np.pi */
    const double two_pi = 2 * pi;
    double m = fmod(pi / 2 - yaw + pi, two_pi);
    if (m != 0) {
        if (m < 0) {
            m += two_pi;
        }
    } else {
        m = 0.0;
    }
    return m - pi;
}

long msc_pack_control_enu(msc_tx_t *tx, int k, const int32_t *rows, uint32_t time_boot_ms,
                          const double *q, const double *rates, const double *thrust,
                          const double *ref, int ref_stride, const int32_t *ref_at, int parts,
                          uint8_t *out, size_t out_cap, size_t start, uint32_t *off, uint16_t *len)
{
    const uint16_t mask = ref_at[3] >= 0 ? 0 : PT_NO_YAW;
    const double s = sqrt(0.5);
    const int link = (parts & MSC_CONTROL_LINK) != 0, log = (parts & MSC_CONTROL_LOG) != 0;
    size_t used = start;
    int i;
    const long bad = control_batch_error(tx, k, rows, out_cap, start,
                                         (link ? MSC_SAT_FRAME_MAX : 0) + (log ? MSC_PTL_FRAME_MAX : 0));
    if (bad) {
        return bad;
    }
    for (i = 0; i < k; i++) {
        const int r = rows[i];
        if (link) {
            const double *qe = q + 4 * (size_t)r, *we = rates + 3 * (size_t)r;
            double qn[4], wn[3];
            int c;
            /* quat_enu_flu_to_ned_frd: q_T q q_F written out, then w >= 0 */
            qn[0] = (qe[0] + qe[3]) * s;
            qn[1] = (qe[1] + qe[2]) * s;
            qn[2] = (qe[1] - qe[2]) * s;
            qn[3] = (qe[0] - qe[3]) * s;
            if (qn[0] < 0) {
                for (c = 0; c < 4; c++) {
                    qn[c] = flip(qn[c]);
                }
            }
            wn[0] = we[0];
            wn[1] = flip(we[1]);
            wn[2] = flip(we[2]);
            pack_setpoint_row(tx, r, time_boot_ms, qn, wn, thrust[r], out, &used, &off[2 * i], &len[2 * i]);
        }
        if (log) {
            const double *f = ref + (size_t)ref_stride * (size_t)r;
            double p[3], v[3], a[3];
            enu_ned(f + ref_at[0], p);
            enu_ned(f + ref_at[1], v);
            enu_ned(f + ref_at[2], a);
            pack_log_row(tx, r, time_boot_ms, p, v, a, mask, mask ? 0.0 : yaw_ned(f[ref_at[3]]),
                         mask ? 0.0 : -f[ref_at[4]], out, &used, &off[2 * i + 1], &len[2 * i + 1]);
        }
    }
    return (long)(used - start);
}

long msc_pack_att_pos_mocap(msc_tx_t *tx, int k, const int32_t *rows, const uint8_t *to_vehicle,
                            const uint64_t *time_usec, const double *pos, const double *q,
                            uint8_t *out, size_t out_cap, uint32_t *off, uint16_t *len)
{
    mavlink_message_t msg;
    mavlink_status_t st;
    mavlink_signing_t sg;
    float cov[21];
    size_t used = 0;
    int i;
    if (!rows_valid(tx->n, k, rows)) {
        return MSC_ERR_ROW;
    }
    if (k > 0 && out_cap / (size_t)k < (size_t)MSC_APM_FRAME_MAX) {
        return MSC_ERR_CAPACITY;
    }
    /* MAVLink: NaN as the first element means the covariance is unknown
     * (mavlink_boundary._UNKNOWN_COVARIANCE) */
    memset(cov, 0, sizeof cov);
    cov[0] = NAN;
    for (i = 0; i < k; i++) {
        const int r = rows[i];
        const double *qi = q + 4 * i, *p = pos + 3 * i;
        uint8_t *seq = to_vehicle[i] ? &tx->link_seq[r] : &tx->log_seq[r];
        const uint8_t comp = to_vehicle[i] ? tx->link_component : tx->log_component;
        float qf[4];
        qf[0] = (float)qi[0]; qf[1] = (float)qi[1]; qf[2] = (float)qi[2]; qf[3] = (float)qi[3];
        if (to_vehicle[i]) {
            link_status(tx, r, &st, &sg);
        } else {
            stream_status(&st, *seq);
        }
        mavlink_msg_att_pos_mocap_pack_status(tx->src_system, comp, &st, &msg, time_usec[i], qf,
                                              (float)p[0], (float)p[1], (float)p[2], cov);
        if (to_vehicle[i]) {
            link_done(tx, r, &st, &sg);
        } else {
            *seq = st.current_tx_seq;
        }
        emit(&msg, out, &used, &off[i], &len[i]);
    }
    return (long)used;
}

/* ---- rx ---- */

typedef struct {
    mavlink_message_t msg;        /* mavgen's frame buffer, this row's own */
    mavlink_status_t status;      /* mavgen's parser state (signing NULL: not checked) */
    mavlink_signing_t signing;    /* with a key: the key and the newest timestamp seen */
    mavlink_signing_streams_t streams;   /* the last timestamp of each sender (replays) */
    uint16_t held;                /* bytes of the partial frame consumed so far */
    uint16_t skip;                /* bytes still to drop of a frame with bad incompat_flags */
} rx_row_t;

struct msc_parser {
    int n;
    rx_row_t row[1];              /* n of them (the struct hack: size from msc_parser_size) */
};

size_t msc_parser_size(int n)
{
    return offsetof(struct msc_parser, row) + (size_t)(n > 0 ? n : 1) * sizeof(rx_row_t);
}

static void row_reset(rx_row_t *s)
{
    s->status.parse_state = MAVLINK_PARSE_STATE_IDLE;   /* as mavlink_reset_channel_status */
    s->held = 0;
    s->skip = 0;
}

void msc_parser_init(msc_parser_t *p, int n)
{
    memset(p, 0, msc_parser_size(n));
    p->n = n;
}

void msc_parser_set_key(msc_parser_t *p, const uint8_t *key, uint64_t timestamp)
{
    int r;
    for (r = 0; r < p->n; r++) {
        rx_row_t *s = &p->row[r];
        memset(&s->signing, 0, sizeof s->signing);
        memcpy(s->signing.secret_key, key, sizeof s->signing.secret_key);
        s->signing.timestamp = timestamp;
        memset(&s->streams, 0, sizeof s->streams);
        s->status.signing = &s->signing;
        s->status.signing_streams = &s->streams;
    }
}

void msc_parser_reset(msc_parser_t *p, int row)
{
    if (row >= 0 && row < p->n) {
        row_reset(&p->row[row]);
    }
}

int msc_parser_pending(const msc_parser_t *p, int row)
{
    if (row < 0 || row >= p->n) {
        return 0;
    }
    return p->row[row].held;
}

/* The frame as it was on the wire, from mavgen's buffer (mavlink_msg_to_send_buffer
 * would trim trailing zeros that the sender may have kept, changing the bytes). */
static uint16_t raw_frame(const mavlink_message_t *m, uint8_t *out)
{
    uint16_t n = 0;
    out[n++] = m->magic;
    out[n++] = m->len;
    if (m->magic == MAVLINK_STX) {
        out[n++] = m->incompat_flags;
        out[n++] = m->compat_flags;
    }
    out[n++] = m->seq;
    out[n++] = m->sysid;
    out[n++] = m->compid;
    out[n++] = (uint8_t)(m->msgid & 0xFF);
    if (m->magic == MAVLINK_STX) {
        out[n++] = (uint8_t)((m->msgid >> 8) & 0xFF);
        out[n++] = (uint8_t)((m->msgid >> 16) & 0xFF);
    }
    memcpy(out + n, _MAV_PAYLOAD(m), m->len);
    n = (uint16_t)(n + m->len);
    out[n++] = m->ck[0];
    out[n++] = m->ck[1];
    if (m->magic == MAVLINK_STX && (m->incompat_flags & MAVLINK_IFLAG_SIGNED)) {
        memcpy(out + n, m->signature, MAVLINK_SIGNATURE_BLOCK_LEN);
        n = (uint16_t)(n + MAVLINK_SIGNATURE_BLOCK_LEN);
    }
    return n;
}

static void decode_fields(const mavlink_message_t *m, msc_rx_record_t *r)
{
    switch (m->msgid) {
    case MAVLINK_MSG_ID_HEARTBEAT: {
        mavlink_heartbeat_t hb;
        mavlink_msg_heartbeat_decode(m, &hb);
        r->type = hb.type;
        r->autopilot = hb.autopilot;
        r->base_mode = hb.base_mode;
        r->custom_mode = hb.custom_mode;
        r->system_status = hb.system_status;
        break;
    }
    case MAVLINK_MSG_ID_SYS_STATUS: {
        mavlink_sys_status_t ss;
        mavlink_msg_sys_status_decode(m, &ss);
        r->battery_remaining = ss.battery_remaining;
        r->voltage_battery = ss.voltage_battery;
        break;
    }
    case MAVLINK_MSG_ID_COMMAND_ACK: {
        mavlink_command_ack_t ack;
        mavlink_msg_command_ack_decode(m, &ack);
        r->command = ack.command;
        r->result = ack.result;
        r->target_system = ack.target_system;
        r->target_component = ack.target_component;
        break;
    }
    default:
        break;
    }
}

/* where msc_parse writes, and how far it got */
typedef struct {
    msc_rx_record_t *rec;
    long rec_cap, n_rec;
    uint8_t *raw;
    size_t raw_cap, raw_used;
} sink_t;

/* Feed one byte of row r. Returns 0, or MSC_ERR_CAPACITY if a good frame did not fit. */
static int feed(rx_row_t *s, int r, uint8_t c, uint32_t *cnt, sink_t *out)
{
    uint8_t res;
    if (s->skip > 0) {
        s->skip--;
        cnt[MSC_RX_BAD_BYTES]++;
        return 0;
    }
    if (s->status.parse_state <= MAVLINK_PARSE_STATE_IDLE) {
        if (c != MAVLINK_STX && c != MAVLINK_STX_MAVLINK1) {
            cnt[MSC_RX_BAD_BYTES]++;      /* mavgen skips it silently */
            return 0;
        }
    } else if (s->status.parse_state == MAVLINK_PARSE_STATE_GOT_LENGTH
               && (c & ~MAVLINK_IFLAG_MASK) != 0) {
        /* drop the whole frame the header announces, as pymavlink does (this
         * byte and the 2 before it counted here, the rest as they arrive) */
        s->skip = (uint16_t)(s->msg.len + MAVLINK_NUM_NON_PAYLOAD_BYTES - 3
                             + ((c & MAVLINK_IFLAG_SIGNED) ? MAVLINK_SIGNATURE_BLOCK_LEN : 0));
        cnt[MSC_RX_BAD_BYTES] += (uint32_t)s->held + 1u;
        s->held = 0;
        s->status.parse_state = MAVLINK_PARSE_STATE_IDLE;
        return 0;
    }
    s->held++;
    res = mavlink_frame_char_buffer(&s->msg, &s->status, c, NULL, NULL);
    if (res == MAVLINK_FRAMING_INCOMPLETE
        || s->status.parse_state == MAVLINK_PARSE_STATE_SIGNATURE_WAIT_BAD_CRC) {
        /* a signed frame with a bad CRC: mavgen says BAD_CRC at the CRC and again after
         * the signature; the frame ends with the second */
        if (s->status.parse_state == MAVLINK_PARSE_STATE_IDLE) {
            /* mavgen gave up on the frame (not reached with a 255-byte payload buffer
             * and the incompat_flags check above; kept so that no byte goes uncounted) */
            cnt[MSC_RX_BAD_BYTES] += s->held;
            s->held = 0;
        }
        return 0;
    }
    s->held = 0;
    if (res == MAVLINK_FRAMING_BAD_SIGNATURE) {      /* only with a key set */
        cnt[MSC_RX_BAD_SIGNATURE]++;
        return 0;
    }
    if (res != MAVLINK_FRAMING_OK) {
        /* BAD_CRC: a bad CRC, or an id mavgen has no CRC extra for */
        cnt[mavlink_get_msg_entry(s->msg.msgid) == NULL ? MSC_RX_UNKNOWN_ID : MSC_RX_BAD_CRC]++;
        return 0;
    }
    {
        const uint16_t flen = (uint16_t)(s->msg.len + MAVLINK_NUM_NON_PAYLOAD_BYTES
                                         + ((s->msg.incompat_flags & MAVLINK_IFLAG_SIGNED) ? MAVLINK_SIGNATURE_BLOCK_LEN : 0)
                                         - (s->msg.magic == MAVLINK_STX ? 0 : 4));
        msc_rx_record_t *rec;
        if (out->n_rec >= out->rec_cap || out->raw_cap - out->raw_used < flen) {
            return MSC_ERR_CAPACITY;
        }
        rec = &out->rec[out->n_rec++];
        memset(rec, 0, sizeof *rec);
        rec->row = r;
        rec->msgid = s->msg.msgid;
        rec->seq = s->msg.seq;
        rec->sysid = s->msg.sysid;
        rec->compid = s->msg.compid;
        rec->offset = (uint32_t)out->raw_used;
        rec->length = raw_frame(&s->msg, out->raw + out->raw_used);
        out->raw_used += rec->length;
        decode_fields(&s->msg, rec);
        cnt[MSC_RX_FRAMES]++;
    }
    return 0;
}

long msc_parse(msc_parser_t *p, int k, const int32_t *rows, const uint32_t *chunk_off,
               const uint32_t *chunk_len, const uint8_t *in, int datagrams,
               msc_rx_record_t *rec, long rec_cap, uint8_t *raw, size_t raw_cap,
               size_t *raw_used, uint32_t *counts)
{
    sink_t out;
    int i;
    out.rec = rec;
    out.rec_cap = rec_cap;
    out.n_rec = 0;
    out.raw = raw;
    out.raw_cap = raw_cap;
    out.raw_used = 0;
    *raw_used = 0;
    if (!rows_valid(p->n, k, rows)) {
        return MSC_ERR_ROW;
    }
    for (i = 0; i < k; i++) {
        const int r = rows[i];
        rx_row_t *s = &p->row[r];
        uint32_t *cnt = counts + (size_t)r * MSC_RX_NCOUNTS;
        const uint8_t *b = in + chunk_off[i];
        uint32_t j;
        for (j = 0; j < chunk_len[i]; j++) {
            if (feed(s, r, b[j], cnt, &out) != 0) {
                *raw_used = out.raw_used;
                return MSC_ERR_CAPACITY;
            }
        }
        if (datagrams) {
            cnt[MSC_RX_BAD_BYTES] += s->held;    /* the skipped rest never arrived */
            row_reset(s);
        }
    }
    *raw_used = out.raw_used;
    return out.n_rec;
}
