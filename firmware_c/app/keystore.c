/* The signing key and timestamp on flash, see keystore.h. */
#include "keystore.h"
#include <string.h>

#define ERASED 0xFFFFFFFFu
#define KEY_WORDS 8u                    /* 32 bytes */
/* key record: magic, key[8], timestamp lo, hi, check (the sum of the words before it, + 1) */
#define REC_WORDS (1u + KEY_WORDS + 3u)

static uint32_t word_at(const keystore_t *ks, uint32_t addr) { return *ks->read(addr); }

static uint32_t check_of(const uint32_t *w, unsigned n)
{
    uint32_t sum = 1u;
    unsigned i;
    for (i = 0; i < n; i++) {
        sum += w[i] * (2u * i + 1u);    /* position-weighted: a swapped word is caught */
    }
    return sum;
}

/* the newest slot of one log page, 0 if it has none; *used = slots written */
static uint64_t newest_in(const keystore_t *ks, uint32_t page, uint32_t *used)
{
    uint64_t best = 0;
    uint32_t slots = ks->page_bytes / 8u, i;
    for (i = 0; i < slots; i++) {
        uint32_t lo = word_at(ks, page + 8u * i), hi = word_at(ks, page + 8u * i + 4u);
        uint64_t t;
        if (lo == ERASED && hi == ERASED) {
            break;                      /* slots are written in order: the rest are free */
        }
        if (lo == ERASED) {
            continue;                   /* written high word first: a reset cut this one */
        }
        t = ((uint64_t)hi << 32) | lo;
        best = t > best ? t : best;
    }
    *used = i;
    return best;
}

int keystore_load(const keystore_t *ks, uint8_t key[32], uint64_t *timestamp)
{
    uint32_t w[REC_WORDS], used;
    uint64_t t0, t1, t;
    unsigned i;
    for (i = 0; i < REC_WORDS; i++) {
        w[i] = word_at(ks, ks->key_page + 4u * i);
    }
    if (w[0] != KS_MAGIC || word_at(ks, ks->key_page + 4u * REC_WORDS) != check_of(w, REC_WORDS)) {
        return 0;
    }
    memcpy(key, &w[1], 32);
    t = ((uint64_t)w[1 + KEY_WORDS + 1] << 32) | w[1 + KEY_WORDS];
    t0 = newest_in(ks, ks->log_page[0], &used);
    t1 = newest_in(ks, ks->log_page[1], &used);
    t0 = t0 > t1 ? t0 : t1;
    t0 = t0 > 0 ? t0 + KS_SAVE_PERIOD : 0;
    *timestamp = t0 > t ? t0 : t;
    return 1;
}

int keystore_save_key(const keystore_t *ks, const uint8_t key[32], uint64_t timestamp)
{
    uint32_t w[REC_WORDS];
    unsigned i;
    int zero = 1;
    for (i = 0; i < 32; i++) {
        zero &= key[i] == 0;
    }
    if (ks->erase(ks->key_page) != 0) {
        return -1;
    }
    if (zero) {
        return 0;                       /* signing off: no record */
    }
    /* the timestamp log keeps its slots: a new key never starts behind the old one's time */
    w[0] = KS_MAGIC;
    memcpy(&w[1], key, 32);
    w[1 + KEY_WORDS] = (uint32_t)timestamp;
    w[1 + KEY_WORDS + 1] = (uint32_t)(timestamp >> 32);
    w[1 + KEY_WORDS + 2] = 0u;          /* reserved */
    for (i = 0; i < REC_WORDS; i++) {
        if (ks->program(ks->key_page + 4u * i, w[i]) != 0) {
            return -1;
        }
    }
    /* the check word last: a reset mid-write leaves no valid record, never a wrong one */
    return ks->program(ks->key_page + 4u * REC_WORDS, check_of(w, REC_WORDS));
}

int keystore_save_timestamp(const keystore_t *ks, uint64_t timestamp)
{
    uint32_t used[2], slots = ks->page_bytes / 8u, addr;
    uint64_t t[2];
    int cur;
    t[0] = newest_in(ks, ks->log_page[0], &used[0]);
    t[1] = newest_in(ks, ks->log_page[1], &used[1]);
    cur = t[1] > t[0] ? 1 : 0;          /* the page holding the newest slot */
    if (used[cur] >= slots) {
        cur = !cur;                     /* full: the other page, erased first (ours stays) */
        if (ks->erase(ks->log_page[cur]) != 0) {
            return -1;
        }
        used[cur] = 0;
    }
    addr = ks->log_page[cur] + 8u * used[cur];
    if (ks->program(addr + 4u, (uint32_t)(timestamp >> 32)) != 0) {
        return -1;
    }
    return ks->program(addr, (uint32_t)timestamp);   /* the low word last: it marks the slot whole */
}
