/*
 * Batched host MAVLink 2 codec of the bridge: the 100 Hz frames of a whole group packed,
 * and the telemetry of a whole group parsed, in one call each (bridge/mavlink/codec/__init__.py
 * is the cffi binding; bridge/mavlink/boundary.py the pymavlink codec it replaces on the
 * hot path, byte for byte).
 *
 * Built on mavgen's C library for common.xml (firmware_c/build/mavlink), only its
 * explicit-state entry points: mavlink_msg_*_pack_status with a mavlink_status_t made
 * per frame from the row's sequence number, and mavlink_frame_char_buffer with a
 * mavlink_message_t / mavlink_status_t owned by each row. The channel arrays behind
 * *_pack_chan / mavlink_parse_char (MAVLINK_COMM_NUM_BUFFERS, static, shared by the
 * process) are never used.
 *
 * Rows are vehicles 0..n-1; every array argument is indexed by row or by the position k
 * in a batch, as said at each function. Inputs are NED / FRD (docs/conventions.md: the
 * caller converts) as double, stored as IEEE float32 rounded to nearest (C99 Annex F
 * conversion; the same as Python's struct.pack('<f')); NaN passes through unchanged.
 * Nothing blocks, nothing allocates, no globals.
 *
 * This header is plain C99 (no mavgen types) so that cffi can read it: the binding
 * drops the preprocessor lines and hands the rest to ffi.cdef.
 */
#ifndef BATCH_CODEC_H
#define BATCH_CODEC_H
#include <stddef.h>
#include <stdint.h>

enum {
    MSC_FRAME_MAX = 280,          /* [bytes] longest MAVLink 2 frame: 10 + 255 + 2 + 13 */
    MSC_FRAME_MIN = 8,            /* [bytes] shortest frame: MAVLink 1 with no payload */
    MSC_SAT_FRAME_MAX = 64,       /* [bytes] SET_ATTITUDE_TARGET, untruncated and signed (51 + 13) */
    MSC_PTL_FRAME_MAX = 63,       /* [bytes] POSITION_TARGET_LOCAL_NED, untruncated */
    MSC_APM_FRAME_MAX = 145,      /* [bytes] ATT_POS_MOCAP with covariance, untruncated and signed */
    MSC_TARGET_COMPONENT = 1,     /* the vehicle is component 1 (DESIGN.md) */
    /* columns of the per-row receive counters, counts[row * MSC_RX_NCOUNTS + column] */
    MSC_RX_FRAMES = 0,            /* good frames emitted as records */
    MSC_RX_BAD_CRC = 1,           /* frames of a known id whose CRC failed */
    MSC_RX_UNKNOWN_ID = 2,        /* whole frames of an id not in common.xml (CRC not checkable) */
    MSC_RX_BAD_BYTES = 3,         /* bytes in no frame: see msc_parse */
    MSC_RX_BAD_SIGNATURE = 4,     /* with a key: frames unsigned, badly signed or older than their sender's last */
    MSC_RX_NCOUNTS = 5,
    /* the frames msc_pack_control_enu packs (parts: either or both) */
    MSC_CONTROL_LINK = 1,         /* the setpoints, SET_ATTITUDE_TARGET (frames 2i) */
    MSC_CONTROL_LOG = 2,          /* the log frames, POSITION_TARGET_LOCAL_NED (frames 2i + 1) */
    /* errors returned (negative) */
    MSC_ERR_ROW = -1,             /* a row outside 0..n-1 */
    MSC_ERR_CAPACITY = -2         /* an output buffer is too small */
};

/* The sending side of n vehicles: the caller owns every array (numpy in the binding),
 * so that other packers (pymavlink, for the rare frames) can share the counters. */
typedef struct {
    int n;                        /* rows */
    const uint8_t *sysid;         /* [n] vehicle system id: SET_ATTITUDE_TARGET's target_system */
    uint8_t *link_seq;            /* [n] next sequence number of the frames sent to the vehicle */
    uint8_t *log_seq;             /* [n] next sequence number of the frames only logged */
    uint8_t src_system;           /* the base station (255) */
    uint8_t link_component;       /* source component of the link stream (190) */
    uint8_t log_component;        /* source component of the log stream */
    const uint8_t *key;           /* [32] MAVLink 2 signing key of the link stream, or NULL: unsigned */
    uint64_t *sign_ts;            /* [n] each row's signing timestamp (10 us since 2015), advanced by C */
} msc_tx_t;

/*
 * For each i < k, row r = rows[i]: SET_ATTITUDE_TARGET (link stream: link_component,
 * seq link_seq[r], then link_seq[r]++ mod 256; target sysid[r], component 1, type_mask 0)
 * from q[4i..4i+3] (w, x, y, z; body FRD -> world NED), rates[3i..3i+2] (roll, pitch,
 * yaw rate FRD [rad/s]) and thrust[i] (normalised); then POSITION_TARGET_LOCAL_NED (log
 * stream: log_component, log_seq[r]; MAV_FRAME_LOCAL_NED) from pos, vel, acc[3i..3i+2]
 * (NED [m], [m/s], [m/s^2]) and yaw[i], yaw_rate[i] (NED, from north towards east [rad],
 * [rad/s]); yaw and yaw_rate NULL: both 0 and marked ignored in type_mask. Both at
 * time_boot_ms [ms].
 * Frames are written back to back into out: frame 2i (setpoint) and 2i+1 (log) at
 * out + off[j], len[j] bytes (MAVLink 2 drops trailing zero payload bytes, so lengths vary).
 * out_cap must be at least k * (MSC_SAT_FRAME_MAX + MSC_PTL_FRAME_MAX), checked before
 * anything is packed. Returns the bytes written, or MSC_ERR_ROW / MSC_ERR_CAPACITY with
 * nothing written and no sequence number advanced.
 */
long msc_pack_control(msc_tx_t *tx, int k, const int32_t *rows, uint32_t time_boot_ms,
                      const double *q, const double *rates, const double *thrust,
                      const double *pos, const double *vel, const double *acc,
                      const double *yaw, const double *yaw_rate,
                      uint8_t *out, size_t out_cap, uint32_t *off, uint16_t *len);

/*
 * msc_pack_control of ENU / FLU inputs indexed by row (a group's arrays as they are, no
 * gather), the frame change of bridge/mavlink/boundary.py done here, operation for operation
 * (the same doubles, so the same frames; docs/conventions.md):
 *   q      body FLU -> world ENU, q[4r..4r+3] (w, x, y, z) -> s (w + z, x + y, x - y, w - z),
 *          s = sqrt 1/2, negated if its w < 0 (quat_enu_flu_to_ned_frd);
 *   rates  FLU -> FRD, rates[3r..]: (x, y, z) -> (x, -y, -z) (flu_to_frd);
 *   thrust thrust[r] as it is;
 *   pos, vel, acc  ENU -> NED: (x, y, z) -> (y, x, -z) (enu_to_ned), row r's at
 *          ref[ref_stride * r + ref_at[0]], [.. + ref_at[1]], [.. + ref_at[2]] (3 doubles each);
 *   yaw    ref[ref_stride * r + ref_at[3]] -> numpy's mod(pi/2 - yaw + pi, 2 pi) - pi
 *          (enu_yaw_to_ned), yaw rate ref[.. + ref_at[4]] -> its negative (about down);
 *          ref_at[3] < 0: no yaw (ignored, as msc_pack_control's NULL).
 * A negation keeps a NaN as numpy's multiplication by -1 does (its sign too); NaN still
 * passes through. Frames, off, len, capacity and errors as msc_pack_control, with two
 * differences: only the frames of ``parts`` are packed (MSC_CONTROL_LINK, MSC_CONTROL_LOG or
 * both; the other entries of off and len untouched, so the setpoints can be packed and sent
 * first and the log frames packed after, each stream's sequence numbers as one call would
 * give them), and from out + start on (start bytes of out already used; off counts from out).
 * The room checked is that of the parts asked for. Returns the bytes written after start.
 */
long msc_pack_control_enu(msc_tx_t *tx, int k, const int32_t *rows, uint32_t time_boot_ms,
                          const double *q, const double *rates, const double *thrust,
                          const double *ref, int ref_stride, const int32_t *ref_at, int parts,
                          uint8_t *out, size_t out_cap, size_t start, uint32_t *off, uint16_t *len);

/*
 * For each i < k, row r = rows[i]: ATT_POS_MOCAP at time_usec[i] [us] with q[4i..] (w, x,
 * y, z; body FRD -> world NED), pos[3i..] (NED [m]) and covariance unknown (NaN, then 20
 * zeros), on the link stream if to_vehicle[i] != 0, else on the log stream (component and
 * sequence number of that stream). Frame i at out + off[i], len[i] bytes. out_cap must
 * be at least k * MSC_APM_FRAME_MAX; returns as msc_pack_control.
 */
long msc_pack_att_pos_mocap(msc_tx_t *tx, int k, const int32_t *rows, const uint8_t *to_vehicle,
                            const uint64_t *time_usec, const double *pos, const double *q,
                            uint8_t *out, size_t out_cap, uint32_t *off, uint16_t *len);

/* One received frame. The decoded fields of the other messages are 0. */
typedef struct {
    uint32_t msgid;
    uint32_t offset;              /* the whole raw frame is raw[offset .. offset + length) */
    uint32_t custom_mode;         /* HEARTBEAT (firmware_c: the failsafe state) */
    int32_t row;
    uint16_t length;
    uint16_t voltage_battery;     /* SYS_STATUS [mV] */
    uint16_t command;             /* COMMAND_ACK */
    uint8_t seq, sysid, compid;   /* header */
    uint8_t type, autopilot, base_mode, system_status;   /* HEARTBEAT */
    int8_t battery_remaining;     /* SYS_STATUS [%], -1 unknown */
    uint8_t result, target_system, target_component;     /* COMMAND_ACK */
} msc_rx_record_t;

/* Parser state of n rows, in memory the caller provides (8-byte aligned). With a key
 * (msc_parser_set_key) every row accepts only frames signed with it and newer than their
 * sender's last (replays), the others counted in MSC_RX_BAD_SIGNATURE. */
typedef struct msc_parser msc_parser_t;

size_t msc_parser_size(int n);
void msc_parser_init(msc_parser_t *p, int n);
/* MAVLink 2 signing: key[32], and the timestamp below which no frame is accepted (10 us since 2015). */
void msc_parser_set_key(msc_parser_t *p, const uint8_t *key, uint64_t timestamp);
/* Forget row's partial frame (not counted; msc_parse counts what it discards). */
void msc_parser_reset(msc_parser_t *p, int row);
/* Bytes of row's partial frame held by the parser (0 between frames; the bytes of a
 * frame being skipped for its incompat_flags are already counted as bad, not held). */
int msc_parser_pending(const msc_parser_t *p, int row);

/*
 * Feed chunk i (in[chunk_off[i] .. + chunk_len[i]), received from row rows[i]) to that
 * row's parser, chunks in order. Every completed good frame of a message in common.xml
 * gives one record (in rec, at most rec_cap) and its raw bytes (appended to raw, at most
 * raw_cap; *raw_used set to the bytes written). counts (n x MSC_RX_NCOUNTS, see the enum)
 * are incremented, never reset. A frame of a known id with a bad CRC, or of an unknown
 * id, is consumed whole and counted; bytes outside frames (scanned while looking for a
 * start byte, a frame announcing unknown incompat_flags, a partial frame dropped at a
 * datagram end) are counted as bad bytes. With datagrams != 0 each chunk is a whole
 * datagram: the row's parser is reset after it, its partial frame counted as bad bytes.
 * Returns the records written, or MSC_ERR_ROW (nothing consumed) or MSC_ERR_CAPACITY
 * (state advanced through the frame that did not fit, which is lost: a caller bug, as
 * raw_cap >= total input + MSC_FRAME_MAX * k and rec_cap >= raw_cap / MSC_FRAME_MIN
 * always suffice).
 */
long msc_parse(msc_parser_t *p, int k, const int32_t *rows, const uint32_t *chunk_off,
               const uint32_t *chunk_len, const uint8_t *in, int datagrams,
               msc_rx_record_t *rec, long rec_cap, uint8_t *raw, size_t raw_cap,
               size_t *raw_used, uint32_t *counts);

#endif
