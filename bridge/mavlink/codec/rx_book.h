/*
 * The bookkeeping of a group's received frames, one tick's records (msc_parse) in one call:
 * each vehicle's sequence continuity, loss and frame counts, the candidate stream that
 * may replace its stream (a reboot) and the frames seen since a setpoint-stopping report.
 * bridge/mavlink/telemetry.py (VehicleTelemetry._count_seq) is the reference, rule for
 * rule; its GroupTelemetry owns every array below (numpy) and takes the frames this file
 * leaves to it (MSC_BOOK_STATEFUL, MSC_BOOK_SWITCH) in arrival order, between calls.
 *
 * Plain C99 for cffi as batch_codec.h (whose msc_rx_record_t it reads). Nothing blocks,
 * nothing allocates, no globals.
 */
#ifndef RX_BOOK_H
#define RX_BOOK_H
#include <stdint.h>
#include "batch_codec.h"

enum {
    /* the message ids whose content changes what is known of the vehicle (common.xml) */
    MSC_BOOK_HEARTBEAT = 0,
    MSC_BOOK_SYS_STATUS = 1,
    MSC_BOOK_COMMAND_ACK = 77,
    /* why msc_book_feed returned (msc_book_out_t.stop) */
    MSC_BOOK_DONE = 0,            /* every record taken */
    MSC_BOOK_STATEFUL = 1,        /* record j counted; its message (a HEARTBEAT or COMMAND_ACK) is the
                                     caller's (in_sequence says whether it continued the stream) */
    MSC_BOOK_SWITCH = 2           /* record j untouched (but listed as good): it makes a candidate
                                     stream the vehicle's, whose kept HEARTBEAT the caller believes,
                                     so its whole bookkeeping is the caller's */
};

/* Per row (vehicle) state, arrays [n] the caller owns; "none" values as said. */
typedef struct {
    int n;
    int in_sequence_gap;          /* IN_SEQUENCE_GAP: frames a stream may lose between two */
    int stream_switch;            /* STREAM_SWITCH: frames in a row of a candidate to replace it */
    double stream_silence;        /* STREAM_SILENCE [s]: and the stream silent this long */
    const uint8_t *sysid;         /* the row's system id (other systems' frames: foreign) */
    int32_t *seq;                 /* last sequence number of the stream, -1: none yet */
    double *seq_time;             /* [s] when the stream last continued */
    int64_t *frames;              /* frames of the row's system */
    int64_t *lost;                /* frames lost, from gaps in the sequence */
    int64_t *out_of_sequence;     /* frames that did not continue the stream */
    int64_t *refuted;             /* pending reports withdrawn: another stream spoke */
    int64_t *foreign;             /* frames of another system on the row's channel */
    int32_t *cand_seq;            /* candidate stream: its last sequence number, -1: no candidate */
    int32_t *cand_run;            /* its frames in a row */
    int32_t *cand_first;          /* its first sequence number */
    uint8_t *cand_heard;          /* 1: the caller keeps a HEARTBEAT of it (cleared with it) */
    int32_t *pending;             /* -1: no setpoint-stopping report pending (else the caller's code) */
    int64_t *pending_frames;      /* frames of the stream since the report */
    const uint32_t *counts;       /* [n x MSC_RX_NCOUNTS] the rows' parser counts (msc_parse's) */
} msc_book_t;

/* One tick's records and what msc_book_feed gives back of them; the caller's arrays. */
typedef struct {
    const msc_rx_record_t *rec;   /* the tick's records, msc_parse's, in arrival order */
    long m;                       /* how many */
    long cap;                     /* entries each of good_* and confirm_rows holds, pairs battery (m suffices) */
    int64_t *good_row;            /* the records of the rows' own systems: row, */
    int64_t *good_off;            /* offset and */
    int64_t *good_len;            /* length of the frame */
    int32_t *confirm_rows;        /* when done: the rows of the tick with a report pending */
    int32_t *battery;             /* (row, battery_remaining) of each SYS_STATUS counted, 2 entries */
    long good;                    /* in/out: entries of good_* written so far (0 at the tick's start) */
    int stop;                     /* out: MSC_BOOK_DONE, _STATEFUL or _SWITCH */
    int in_sequence;              /* out, with MSC_BOOK_STATEFUL */
    long confirm;                 /* out, with MSC_BOOK_DONE: rows written to confirm_rows */
    long batteries;               /* in/out: pairs written to battery (0 at the tick's start) */
    int64_t bad;                  /* out, with MSC_BOOK_DONE: the bad frames and bytes of all rows,
                                     counts' MSC_RX_BAD_CRC .. MSC_RX_BAD_SIGNATURE plus foreign */
} msc_book_tick_t;

/*
 * Take records rec[from .. m) of the tick t, each of row rec[i].row. A record of another
 * system than the row's counts in foreign. One of the row's system is listed (row, offset,
 * length) at good_*[t->good++] and counted as VehicleTelemetry._count_seq does, and frames + 1;
 * a SYS_STATUS's battery_remaining is listed in battery (the caller sets it, in this order: it
 * changes nothing else). Returns the index j of the record it stopped at (t->stop): m when done,
 * else a record left to the caller, which calls again from j + 1. When done, confirm_rows[0 .. t->confirm) are the
 * rows of rec[0 .. m) with a report pending, each once. Returns MSC_ERR_ROW at a record of a row
 * outside 0..n-1, MSC_ERR_CAPACITY where good_*, confirm_rows or battery are full (the records
 * before it taken; a caller bug).
 */
long msc_book_feed(msc_book_t *b, msc_book_tick_t *t, long from, double now);

#endif
