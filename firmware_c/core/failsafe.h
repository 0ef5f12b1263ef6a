/*
 * Failsafe state machine (ours; the paper does not describe one).
 *
 *   DISARMED --arm--> ARMED --valid setpoint--> FLYING
 *   ARMED:    no setpoint for armed_timeout (1.0 s)            -> DISARMED
 *   FLYING:   no valid setpoint for sp_timeout (0.2 s)          -> FAILSAFE
 *   FAILSAFE: valid setpoint                                    -> FLYING
 *             no valid setpoint for disarm_timeout (1.0 s)      -> DISARMED (motors off)
 *   any:      disarm -> DISARMED; flight termination -> TERMINATED, latched until
 *             failsafe_init (fw_reset); arm is refused while terminated.
 * Times are counted in ticks of the caller's rate; "for T" means T seconds since the
 * last valid setpoint (or since arming when none came).
 */
#ifndef FAILSAFE_H
#define FAILSAFE_H
#include <stdint.h>
#include "onboard_gen.h"

/* fw_state_t (FW_STATE_DISARMED .. FW_STATE_TERMINATED) is generated from
 * microswarm/onboard.toml, the one list of states the base station reads too */

typedef struct {
    fw_state_t state;
    uint32_t age_ticks;    /* ticks since the last valid setpoint (or arming) */
} failsafe_t;

typedef struct {
    int arm;               /* COMMAND_LONG ARM_DISARM param1 = 1 this tick */
    int disarm;            /* ARM_DISARM param1 = 0 */
    int terminate;         /* DO_FLIGHTTERMINATION */
    int setpoint;          /* a valid setpoint arrived since the last tick */
    uint32_t sp_timeout_ticks;
    uint32_t disarm_timeout_ticks;
    uint32_t armed_timeout_ticks;
} failsafe_in_t;

typedef enum {
    FS_OUT_OFF = 0,        /* rotors stopped */
    FS_OUT_IDLE = 1,       /* rotors at w_min */
    FS_OUT_SETPOINT = 2,   /* fly the latest setpoint */
    FS_OUT_LEVEL = 3       /* level attitude, reduced thrust */
} fs_output_t;

typedef struct {
    fw_state_t state;
    fs_output_t output;
} failsafe_out_t;

void failsafe_init(failsafe_t *self);
void failsafe_step(failsafe_t *self, const failsafe_in_t *in, failsafe_out_t *out);
/* the thing a state means for the rotors */
fs_output_t failsafe_output(fw_state_t state);

#endif
