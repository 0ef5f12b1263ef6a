/*
 * Parameters writable over MAVLink (PARAM_SET). Names, defaults, ranges and the order of
 * the table are declared in microswarm/onboard.toml (generated onboard_gen.h); every float
 * of fw_params_t is one read-write parameter there (params.c checks the count).
 * The gains are stored as the step functions take them, so the app hands them over whole.
 */
#ifndef PARAMS_H
#define PARAMS_H
#include "att_ctrl.h"
#include "estimator.h"

typedef struct {
    att_ctrl_gains_t att;     /* K_R [N m/rad], K_omega [N m s/rad] of eq. 6 */
    estimator_gains_t est;    /* Mahony and mocap correction gains, estimator.h */
    float fs_thrust;          /* failsafe normalised thrust (descends: below hover) */
    float fs_sp_timeout;      /* [s] FLYING -> FAILSAFE without setpoints */
    float fs_disarm_timeout;  /* [s] FAILSAFE -> DISARMED, since the last setpoint */
    float fs_armed_timeout;   /* [s] ARMED -> DISARMED without any setpoint */
    float tel_att_hz;         /* [Hz] ATTITUDE_QUATERNION rate, 0 = off */
    float tel_sys_hz;         /* [Hz] SYS_STATUS rate, 0 = off */
    float gf_enable;          /* onboard geofence on (1) or off (0) */
    float gf_min_x, gf_max_x, gf_min_y, gf_max_y, gf_max_z;   /* [m] its box, world ENU */
} fw_params_t;

/* every parameter at its default (the table's) */
void params_defaults(fw_params_t *p);

/* The table behind PARAM_* messages: index 0..params_count()-1. */
int params_count(void);
const char *params_name(int index);
int params_index(const char *name16);         /* name of up to 16 chars, not 0-terminated at 16; -1 if unknown */
float params_get(const fw_params_t *p, int index);
/* 0 written, -1 read-only, -2 not finite or out of its range */
int params_set(fw_params_t *p, int index, float value);
/* the table's entry: 1 if writable; the default; the writable range (the value for read-only) */
int params_writable(int index);
float params_default(int index);
float params_min(int index);
float params_max(int index);

#endif
