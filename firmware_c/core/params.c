/*
 * The parameter table is const data (names, offsets, defaults, ranges), not state: the
 * values live in the vehicle's fw_params_t. The rows are generated from
 * microswarm/onboard.toml (onboard_gen.h); airframe-derived defaults and the read-only
 * airframe constants are airframe_gen.h's numbers, so both files stay the one source.
 */
#include "params.h"
#include "onboard_gen.h"
#include "fw_assert.h"
#include <math.h>
#include <stddef.h>
#include <string.h>

#define PARAM_RO (-1)   /* offset of a read-only airframe constant */

typedef struct {
    const char *name;   /* at most 16 characters (MAVLink param_id) */
    int offset;         /* offsetof in fw_params_t, or PARAM_RO */
    float def;          /* default; the value itself for PARAM_RO */
    float lo, hi;       /* writable range; the value itself for PARAM_RO */
} param_def_t;

#define ROW_RW(name, field, def, lo, hi) { name, (int)offsetof(fw_params_t, field), def, lo, hi },
#define ROW_RO(name, value) { name, PARAM_RO, value, value, value },

static const param_def_t PARAM_TABLE[] = { ONBOARD_PARAMS(ROW_RW, ROW_RO) };

#define PARAM_N ((int)(sizeof PARAM_TABLE / sizeof PARAM_TABLE[0]))

/* every float of fw_params_t is one read-write row: a member the TOML forgot would stay
 * 0 after params_defaults, so it fails the build here instead */
FW_STATIC_ASSERT(sizeof(fw_params_t) == ONBOARD_PARAM_RW_COUNT * sizeof(float),
                 params_rows_cover_fw_params_t);
/* row i is PARAM_VALUE param_index i: one row per parameter of onboard.toml */
FW_STATIC_ASSERT(PARAM_N == ONBOARD_PARAM_COUNT, param_table_has_one_row_per_index);

void params_defaults(fw_params_t *p)
{
    int i;
    memset(p, 0, sizeof *p);
    for (i = 0; i < PARAM_N; i++) {
        if (PARAM_TABLE[i].offset != PARAM_RO) {
            memcpy((char *)p + PARAM_TABLE[i].offset, &PARAM_TABLE[i].def, sizeof(float));
        }
    }
}

int params_count(void) { return PARAM_N; }

const char *params_name(int index)
{
    return (index >= 0 && index < PARAM_N) ? PARAM_TABLE[index].name : 0;
}

int params_index(const char *name16)
{
    int i;
    for (i = 0; i < PARAM_N; i++) {
        size_t n = strlen(PARAM_TABLE[i].name);
        if (strncmp(PARAM_TABLE[i].name, name16, n) == 0 && (n == 16 || name16[n] == '\0')) {
            return i;
        }
    }
    return -1;
}

float params_get(const fw_params_t *p, int index)
{
    const param_def_t *d = &PARAM_TABLE[index];
    float v;
    if (d->offset == PARAM_RO) {
        return d->lo;
    }
    memcpy(&v, (const char *)p + d->offset, sizeof v);
    return v;
}

int params_set(fw_params_t *p, int index, float value)
{
    const param_def_t *d = &PARAM_TABLE[index];
    if (d->offset == PARAM_RO) {
        return -1;
    }
    if (!isfinite(value) || value < d->lo || value > d->hi) {
        return -2;
    }
    memcpy((char *)p + d->offset, &value, sizeof value);
    return 0;
}

static const param_def_t *row(int index)
{
    return (index >= 0 && index < PARAM_N) ? &PARAM_TABLE[index] : 0;
}

int params_writable(int index) { return row(index) && row(index)->offset != PARAM_RO; }
float params_default(int index) { return row(index) ? row(index)->def : 0.0f; }
float params_min(int index) { return row(index) ? row(index)->lo : 0.0f; }
float params_max(int index) { return row(index) ? row(index)->hi : 0.0f; }
