/*
 * One vehicle: estimator, failsafe, attitude controller (eq. 6), mixer (inverse of
 * eq. 2) and the MAVLink adapter, tied into one 600 Hz tick. The target's app (or the
 * host fleet) owns the instances; nothing here touches hardware.
 *
 * Where the firmware departs from the paper (Kushleyev et al. 2013, 3.3 and 4.1):
 *  - estimator: the paper names only gyro + accelerometer; we use a Mahony filter with
 *    a gyro-bias integral, an |a|-gated accelerometer weight, and a mocap yaw correction
 *    (ATT_POS_MOCAP, about world z only), estimator.h;
 *  - eq. 6 without w x I w compensation; a rate-only mode for body-rate flips, att_ctrl.h;
 *  - the inverse of eq. 2 with a saturation policy (yaw, then thrust, then roll/pitch)
 *    and an idle floor w_min, mixer.h; the paper assumes instantaneous rotors (eq. 1);
 *  - MAVLink v2 instead of the paper's custom radio packets; gains are parameters
 *    (PARAM_SET) instead of fields of every command, mav_offboard.c, mav_param.c;
 *  - a failsafe state machine, which the paper does not describe, failsafe.h.
 */
#ifndef VEHICLE_H
#define VEHICLE_H
#include <stdint.h>
#include "estimator.h"
#include "att_ctrl.h"
#include "mixer.h"
#include "failsafe.h"
#include "mav_adapter.h"

typedef struct {
    fw_params_t params;
    estimator_t est;
    att_ctrl_t att;
    mixer_t mix;
    failsafe_t fs;
    mav_adapter_t mav;
    mav_inbox_t inbox;       /* events received since the last tick */
    setpoint_t setpoint;     /* latest valid setpoint */
    /* last tick's outputs, for status */
    estimator_out_t est_out;
    vec3_t moment_cmd;       /* [N m] */
    float thrust_cmd;        /* [N] */
    uint32_t mixer_clipped;
    uint32_t ticks;
    vec3_t p_mocap;          /* [m] world ENU, the latest position the base station sent */
    int p_known;
    int outside;             /* beyond the geofence: setpoints are ignored */
    float battery_v, battery_a;   /* the latest battery reading (vehicle_in_t) */
} vehicle_t;

typedef struct {
    vec3_t gyro;             /* [rad/s] body FLU */
    vec3_t accel;            /* [m/s^2] specific force, body FLU */
    float battery_v;         /* [V] the pack's terminal voltage; NaN: not measured */
    float battery_a;         /* [A] the current it delivers; NaN: not measured */
} vehicle_in_t;

typedef struct {
    float rotor_speed[4];    /* [rad/s] rotors 1..4; 0 when disarmed */
    fw_state_t state;
} vehicle_out_t;

void vehicle_init(vehicle_t *self, uint8_t sysid);
void vehicle_step(vehicle_t *self, const vehicle_in_t *in, vehicle_out_t *out);
int vehicle_rx(vehicle_t *self, const uint8_t *bytes, int len);          /* the radio as a byte stream (UART) */
int vehicle_rx_wired(vehicle_t *self, const uint8_t *bytes, int len);    /* a wire: SETUP_SIGNING taken here only */
int vehicle_rx_packet(vehicle_t *self, const uint8_t *bytes, int len);   /* one radio packet or datagram */
int vehicle_tx(vehicle_t *self, uint8_t *buf, int cap);
/* MAVLink 2 signing: the key in force and the signing clock (10 us units); returns 1 and
 * fills both when signing is on, 0 when off.  set_signing_key turns it on (the app's boot
 * path, from what it kept in flash: app/keystore.h). */
int vehicle_signing(const vehicle_t *self, uint8_t key[32], uint64_t *timestamp);
void vehicle_set_signing_key(vehicle_t *self, const uint8_t key[32], uint64_t timestamp);

#endif
