/*
 * Onboard geofence (ours; not in the paper, asked for by Crazyswarm users: crazyswarm2 #653):
 * the room's box as parameters (GF_*), checked against the latest mocap position the
 * vehicle was sent (ATT_POS_MOCAP). Outside it, the vehicle ignores setpoints, whatever the
 * link says: the failsafe state machine then levels and descends, and turns the motors off.
 * Pure: no state, world ENU [m].
 */
#ifndef GEOFENCE_H
#define GEOFENCE_H
#include "fw_math.h"

typedef struct {
    int enabled;
    vec3_t min;            /* z of min is unused: the floor is not a fence */
    vec3_t max;
} geofence_t;

/* 1 if p is outside the box (beyond a wall or above the ceiling), 0 inside or disabled */
int geofence_outside(const geofence_t *fence, vec3_t p);

#endif
