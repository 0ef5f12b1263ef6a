/*
 * The signing key and timestamp kept across reboots, on NOR flash (MAVLink 2 signing:
 * "the timestamp must be kept monotonic across reboots", else a frame recorded before a
 * reboot is newer than anything the vehicle remembers and would be accepted again).
 *
 * Three flash pages: one holds the key record; two hold a log of timestamps, 8 bytes per
 * slot, written in turn. The newest timestamp is the largest in either log page, so the
 * log survives a reset at any point: a page is erased only after the other holds a newer
 * slot. Saved once every KS_SAVE_PERIOD (a minute of signing time, a page erase every two
 * hours: 10^5 erase cycles last 20 years); on boot the vehicle starts KS_SAVE_PERIOD past
 * the newest slot, beyond any timestamp it may have sent since, and saves that at once.
 * A slot is written high word first, low word last; a slot whose low word is still erased
 * was cut by a reset and is not believed.
 *
 * The flash itself is the caller's (a HAL on the target, RAM in the tests): erase sets a
 * page to 0xFF, program only clears bits of one 32-bit word, both return 0 on success.
 */
#ifndef KEYSTORE_H
#define KEYSTORE_H
#include <stdint.h>

#define KS_SAVE_PERIOD 6000000u   /* [10 us] a minute of the signing clock */
#define KS_MAGIC 0x4D534B31u      /* "MSK1" */

typedef struct {
    int (*erase)(uint32_t page_addr);
    int (*program)(uint32_t addr, uint32_t word);
    const volatile uint32_t *(*read)(uint32_t addr);   /* memory-mapped on the target */
    uint32_t key_page, log_page[2];                    /* page addresses */
    uint32_t page_bytes;
} keystore_t;

/* The stored key and the timestamp to start from (newest slot + KS_SAVE_PERIOD, at least
 * the key record's own); returns 1 if a key is stored, 0 if none (or all erased). */
int keystore_load(const keystore_t *ks, uint8_t key[32], uint64_t *timestamp);
/* Store a new key (an all-zero key erases the record: signing off) and its timestamp. */
int keystore_save_key(const keystore_t *ks, const uint8_t key[32], uint64_t timestamp);
/* Append the timestamp to the log (call once per KS_SAVE_PERIOD while signing). */
int keystore_save_timestamp(const keystore_t *ks, uint64_t timestamp);

#endif
