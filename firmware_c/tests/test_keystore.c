/* The signing key and clock on flash (app/keystore.c) over an emulated NOR flash: erase
 * sets a page to 0xFF, programming only clears bits (a bit set again is counted as a
 * violation), and a power cut after any number of operations makes the rest fail. */
#include "unit.h"
#include "keystore.h"
#include <string.h>

#define PAGE 1024u
#define PAGES 3u
static uint32_t mem[PAGES * PAGE / 4u];
static long ops_left;                 /* operations before the power cut; -1: never */
static int violations;

static int nor_erase(uint32_t page)
{
    if (ops_left == 0) return -1;
    if (ops_left > 0) ops_left--;
    memset((uint8_t *)mem + page, 0xFF, PAGE);
    return 0;
}

static int nor_program(uint32_t addr, uint32_t word)
{
    uint32_t *w = &mem[addr / 4u];
    if (ops_left == 0) return -1;
    if (ops_left > 0) ops_left--;
    violations += (word & ~*w) != 0;  /* NOR cannot turn a 0 back into a 1 */
    *w &= word;
    return 0;
}

static const volatile uint32_t *nor_read(uint32_t addr) { return &mem[addr / 4u]; }

static keystore_t fresh(void)
{
    keystore_t ks;
    memset(mem, 0xFF, sizeof mem);
    ops_left = -1;
    violations = 0;
    ks.erase = nor_erase; ks.program = nor_program; ks.read = nor_read;
    ks.key_page = 0; ks.log_page[0] = PAGE; ks.log_page[1] = 2u * PAGE;
    ks.page_bytes = PAGE;
    return ks;
}

static void key_of(uint8_t key[32], int seed)
{
    int i;
    for (i = 0; i < 32; i++) key[i] = (uint8_t)(seed * 31 + i * 7 + 1);
}

/* GIVEN an erased flash, then an all-zero one WHEN the key is loaded THEN there is none */
static void testThatAnErasedOrZeroFlashHoldsNoKey(int *fails)
{
    /* Fixture */
    keystore_t ks = fresh();
    uint8_t key[32];
    uint64_t ts = 7;

    /* Test, Assert */
    CHECK(keystore_load(&ks, key, &ts) == 0);
    memset(mem, 0, sizeof mem);       /* all zero (never erased) is no record either */
    CHECK(keystore_load(&ks, key, &ts) == 0);
}

/* GIVEN a saved key WHEN the clock is saved 300 times (more than both log pages, 128 slots
 * each, so each is erased in turn) THEN key and clock load back, the clock a save period
 * past the newest entry, and no bit was programmed from 0 to 1 */
static void testThatKeyAndClockSurviveAndTheClockStartsAPeriodAhead(int *fails)
{
    /* Fixture */
    keystore_t ks = fresh();
    uint8_t key[32], got[32];
    uint64_t ts = 0, t = 0x0000123456789ABCull;   /* 48-bit signing clock, high word used */
    int k;
    key_of(key, 1);
    CHECK(keystore_save_key(&ks, key, t) == 0);
    CHECK(keystore_load(&ks, got, &ts) == 1 && memcmp(got, key, 32) == 0 && ts == t);

    /* Test */
    for (k = 1; k <= 300; k++) {
        CHECK(keystore_save_timestamp(&ks, t + (uint64_t)k * KS_SAVE_PERIOD) == 0);
    }

    /* Assert */
    CHECK(keystore_load(&ks, got, &ts) == 1);
    CHECK(ts == t + 301ull * KS_SAVE_PERIOD);
    CHECK(violations == 0);
}

/* GIVEN a key and 130 saves WHEN the 131st..140th saves are cut after every possible
 * number of operations THEN the loaded clock is at least the last completed save + a period
 * (never back) and at most a period past the last attempted one */
static void testThatAPowerCutAtAnyPointNeverMovesTheClockBack(int *fails)
{
    long cut;
    for (cut = 0; cut < 40; cut++) {
        /* Fixture */
        keystore_t ks = fresh();
        uint8_t key[32], got[32];
        uint64_t ts = 0, t0 = 1000000000ull, done = t0;
        int k;
        key_of(key, 2);
        keystore_save_key(&ks, key, t0);
        for (k = 1; k <= 130; k++) {
            keystore_save_timestamp(&ks, t0 + (uint64_t)k * KS_SAVE_PERIOD);
        }
        done = t0 + 130ull * KS_SAVE_PERIOD;

        /* Test */
        ops_left = cut;
        for (k = 131; k <= 140; k++) {
            if (keystore_save_timestamp(&ks, t0 + (uint64_t)k * KS_SAVE_PERIOD) == 0) {
                done = t0 + (uint64_t)k * KS_SAVE_PERIOD;
            }
        }
        ops_left = -1;

        /* Assert */
        CHECK(keystore_load(&ks, got, &ts) == 1 && memcmp(got, key, 32) == 0);
        CHECK(ts >= done + KS_SAVE_PERIOD);
        CHECK(ts <= t0 + 141ull * KS_SAVE_PERIOD);
    }
}

/* GIVEN key 3 saved WHEN its replacement by key 4 (14 operations: erase, 12 words, the
 * check word last) is cut after every possible number of operations THEN cut before the
 * erase, key 3 stays; cut after it, no key; all 14 done, key 4: never a wrong key */
static void testThatACutKeyWriteLeavesNoKeyNeverAWrongOne(int *fails)
{
    long cut;
    for (cut = 0; cut <= 14; cut++) {
        /* Fixture */
        keystore_t ks = fresh();
        uint8_t old[32], key[32], got[32];
        uint64_t ts = 0;
        int found;
        key_of(old, 3);
        keystore_save_key(&ks, old, 5);
        key_of(key, 4);

        /* Test */
        ops_left = cut;
        keystore_save_key(&ks, key, 6);
        ops_left = -1;
        found = keystore_load(&ks, got, &ts);

        /* Assert */
        if (cut == 0) {
            CHECK(found == 1 && memcmp(got, old, 32) == 0 && ts == 5);
        } else if (cut < 14) {
            CHECK(found == 0);
        } else {
            CHECK(found == 1 && memcmp(got, key, 32) == 0 && ts == 6);
        }
    }
}

/* GIVEN a key and a clock entry WHEN an all-zero key is saved (signing off) and later a
 * key with an older timestamp THEN there is no key in between, and the new key's clock
 * starts past the old one's, not at its own older timestamp */
static void testThatAnAllZeroKeyRemovesTheRecordButNotTheClock(int *fails)
{
    /* Fixture */
    keystore_t ks = fresh();
    uint8_t key[32], zero[32], got[32];
    uint64_t ts = 0;
    key_of(key, 5);
    memset(zero, 0, sizeof zero);
    keystore_save_key(&ks, key, 100);
    keystore_save_timestamp(&ks, 50000000ull);

    /* Test */
    CHECK(keystore_save_key(&ks, zero, 0) == 0);
    CHECK(keystore_load(&ks, got, &ts) == 0);
    keystore_save_key(&ks, key, 100);

    /* Assert */
    CHECK(keystore_load(&ks, got, &ts) == 1 && ts == 50000000ull + KS_SAVE_PERIOD);
}

int main(void)
{
    int fails = 0;
    RUN(testThatAnErasedOrZeroFlashHoldsNoKey);
    RUN(testThatKeyAndClockSurviveAndTheClockStartsAPeriodAhead);
    RUN(testThatAPowerCutAtAnyPointNeverMovesTheClockBack);
    RUN(testThatACutKeyWriteLeavesNoKeyNeverAWrongOne);
    RUN(testThatAnAllZeroKeyRemovesTheRecordButNotTheClock);
    return fails != 0;
}
