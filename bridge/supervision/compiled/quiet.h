/*
 * Whether a steady hover's tick is quiet, in one call (bridge/supervision/rules.py: _quiet
 * and the conditions it reads, bridge/supervision/conditions.py; the Python is the reference).
 *
 * The caller has found the state steady (rules._steady_state: no rule but the base station's
 * heartbeat can fire on it whatever the conditions). The tick is then quiet when none of the
 * conditions that could make a rule fire holds for any row i < n:
 *   - its firmware reports an alarm: fw_alarm[fw_code[i]] (a code outside 0..fw_codes-1: not quiet);
 *   - its link is silent: link_grace and not (t - last_frame[i] <= limit[MS_QUIET_LINK_LOST])
 *     (NaN, never heard: silent);
 *   - it is unseen: unseen[i] > limit[MS_QUIET_MOCAP_FAILSAFE] or > limit[MS_QUIET_MOCAP_DISARM];
 *   - it flies on its floor: flying[phase[i]] and pos[3i + 2] < floor_z[i] + limit[MS_QUIET_ON_GROUND_Z]
 *     (a phase outside 0..phases-1: not quiet);
 *   - it is outside the room: pos[3i + c] < walls[c] or > walls[3 + c] for a c < 3;
 *   - its battery is low: battery_limit > 0 and (uint64) battery[i] <= battery_limit (-1, not
 *     reported: never).
 * Comparisons as numpy's (a NaN compares false). Returns 1 (quiet) or 0.
 */
#ifndef MS_QUIET_H
#define MS_QUIET_H

#include <stdint.h>

enum {
    MS_QUIET_MOCAP_FAILSAFE = 0,   /* limit[]: [s] unseen longer: the host failsafe */
    MS_QUIET_MOCAP_DISARM = 1,     /* [s] unseen longer: disarm */
    MS_QUIET_LINK_LOST = 2,        /* [s] no telemetry for longer: the link is lost */
    MS_QUIET_ON_GROUND_Z = 3,      /* [m] above its floor lower than this: on its floor */
    MS_QUIET_LIMITS = 4
};

int ms_supervision_quiet(int n, double t, const double *unseen, const int64_t *fw_code,
                         const uint8_t *fw_alarm, int fw_codes, const double *last_frame,
                         int link_grace, const int64_t *battery, int battery_limit, const double *pos,
                         const intptr_t *phase, const uint8_t *flying, int phases,
                         const double *floor_z, const double *walls, const double *limit);

#endif
