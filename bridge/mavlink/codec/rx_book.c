/*
 * The bookkeeping of received frames, see rx_book.h. Each rule is VehicleTelemetry._count_seq's
 * (bridge/mavlink/telemetry.py), in its order; tests/test_rx_book_differential.py feeds both
 * the same ticks and compares every field.
 */
#include "rx_book.h"

/* (a - b - 1) mod 256 as Python's % gives it (0..255) for sequence numbers a, b in 0..255 */
static int seq_gap(int a, int b)
{
    return (a - b - 1 + 512) % 256;
}

/* the messages whose effect on the vehicle's state is the caller's, in arrival order */
static int stateful(uint32_t msgid)
{
    return msgid == MSC_BOOK_HEARTBEAT || msgid == MSC_BOOK_COMMAND_ACK;
}

static void drop_candidate(msc_book_t *b, int r)
{
    b->cand_seq[r] = -1;
    b->cand_heard[r] = 0;
}

/* Whether frame seq of row r would make its candidate stream the row's while a HEARTBEAT of
 * the candidate is kept: then the frame is the caller's (it believes that HEARTBEAT). Reads only. */
static int switches_with_heartbeat(const msc_book_t *b, int r, int seq, double now)
{
    int run;
    if (b->seq[r] < 0 || seq_gap(seq, b->seq[r]) <= b->in_sequence_gap) {
        return 0;
    }
    if (b->cand_seq[r] < 0 || seq_gap(seq, b->cand_seq[r]) > b->in_sequence_gap) {
        return 0;                 /* a new candidate: nothing kept of it */
    }
    run = b->cand_run[r] + 1;
    return b->cand_heard[r] && run >= b->stream_switch && now - b->seq_time[r] >= b->stream_silence;
}

/* _count_seq: 1 if frame seq continues row r's stream (its loss counted), else 0 (a candidate
 * stream, taken as the stream after stream_switch frames in a row once the old is silent;
 * a report pending is withdrawn). Never called where switches_with_heartbeat holds. */
static int count_seq(msc_book_t *b, int r, int seq, double now)
{
    int gap;
    if (b->seq[r] < 0) {
        b->seq[r] = seq;
        b->seq_time[r] = now;
        return 1;
    }
    gap = seq_gap(seq, b->seq[r]);
    if (gap <= b->in_sequence_gap) {
        b->lost[r] += gap;
        b->seq[r] = seq;
        b->seq_time[r] = now;
        drop_candidate(b, r);
        if (b->pending[r] >= 0) {
            b->pending_frames[r] += 1;
        }
        return 1;
    }
    if (b->pending[r] >= 0) {     /* two talkers on the vehicle's system: believe neither */
        b->pending[r] = -1;
        b->refuted[r] += 1;
    }
    if (b->cand_seq[r] >= 0 && seq_gap(seq, b->cand_seq[r]) <= b->in_sequence_gap) {
        b->cand_seq[r] = seq;
        b->cand_run[r] += 1;
    } else {
        b->cand_seq[r] = seq;
        b->cand_run[r] = 1;
        b->cand_heard[r] = 0;
        b->cand_first[r] = seq;
    }
    if (b->cand_run[r] >= b->stream_switch && now - b->seq_time[r] >= b->stream_silence) {
        int jump = seq_gap(b->cand_first[r], b->seq[r]);
        if (jump < 128) {         /* a burst of loss, not a reboot: count it */
            b->lost[r] += jump;
        }
        b->seq[r] = seq;
        b->seq_time[r] = now;
        drop_candidate(b, r);     /* nothing kept of it (switches_with_heartbeat) */
        return 1;
    }
    b->out_of_sequence[r] += 1;
    return 0;
}

static int listed(const int32_t *rows, long k, int32_t r)
{
    long i;
    for (i = 0; i < k; i++) {
        if (rows[i] == r) {
            return 1;
        }
    }
    return 0;
}

long msc_book_feed(msc_book_t *b, msc_book_tick_t *t, long from, double now)
{
    long j, k;
    for (j = from; j < t->m; j++) {
        const msc_rx_record_t *x = &t->rec[j];
        int r = x->row;
        int in_sequence;
        if (r < 0 || r >= b->n) {
            return MSC_ERR_ROW;
        }
        if (x->sysid != b->sysid[r]) {    /* another system on this vehicle's channel */
            b->foreign[r] += 1;
            continue;
        }
        if (t->good >= t->cap) {
            return MSC_ERR_CAPACITY;
        }
        t->good_row[t->good] = r;
        t->good_off[t->good] = x->offset;
        t->good_len[t->good] = x->length;
        t->good += 1;
        if (switches_with_heartbeat(b, r, x->seq, now)) {
            t->stop = MSC_BOOK_SWITCH;
            return j;
        }
        in_sequence = count_seq(b, r, x->seq, now);
        b->frames[r] += 1;
        if (stateful(x->msgid)) {
            t->stop = MSC_BOOK_STATEFUL;
            t->in_sequence = in_sequence;
            return j;
        }
        if (x->msgid == MSC_BOOK_SYS_STATUS) {
            if (t->batteries >= t->cap) {
                return MSC_ERR_CAPACITY;
            }
            t->battery[2 * t->batteries] = r;
            t->battery[2 * t->batteries + 1] = x->battery_remaining;
            t->batteries += 1;
        }
    }
    t->stop = MSC_BOOK_DONE;
    t->bad = 0;
    for (k = 0; k < b->n; k++) {
        const uint32_t *c = &b->counts[k * MSC_RX_NCOUNTS];
        t->bad += (int64_t)c[MSC_RX_BAD_CRC] + c[MSC_RX_UNKNOWN_ID] + c[MSC_RX_BAD_BYTES] + c[MSC_RX_BAD_SIGNATURE]
                  + b->foreign[k];
    }
    t->confirm = 0;
    for (k = 0; k < t->m; k++) {          /* the rows fed this tick with a report pending */
        int32_t r = t->rec[k].row;
        if (b->pending[r] >= 0 && !listed(t->confirm_rows, t->confirm, r)) {
            if (t->confirm >= t->cap) {
                return MSC_ERR_CAPACITY;
            }
            t->confirm_rows[t->confirm++] = r;
        }
    }
    return t->m;
}
