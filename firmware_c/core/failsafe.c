#include "failsafe.h"

void failsafe_init(failsafe_t *self)
{
    self->state = FW_STATE_DISARMED;
    self->age_ticks = 0;
}

fs_output_t failsafe_output(fw_state_t state)
{
    switch (state) {
    case FW_STATE_ARMED: return FS_OUT_IDLE;
    case FW_STATE_FLYING: return FS_OUT_SETPOINT;
    case FW_STATE_FAILSAFE: return FS_OUT_LEVEL;
    default: return FS_OUT_OFF;
    }
}

void failsafe_step(failsafe_t *self, const failsafe_in_t *in, failsafe_out_t *out)
{
    /* age saturates instead of wrapping, so a long-disarmed vehicle cannot time "in" */
    if (in->setpoint) {
        self->age_ticks = 0;
    } else if (self->age_ticks < UINT32_MAX) {
        self->age_ticks++;
    }

    if (in->terminate) {
        self->state = FW_STATE_TERMINATED;
    }
    if (self->state == FW_STATE_TERMINATED) {
        /* latched: arm and disarm are ignored (mav_adapter NACKs the arm) */
    } else if (in->disarm) {
        self->state = FW_STATE_DISARMED;
    } else if (in->arm && self->state == FW_STATE_DISARMED) {
        self->state = FW_STATE_ARMED;
        self->age_ticks = 0;
    } else {
        switch (self->state) {
        case FW_STATE_ARMED:
            if (in->setpoint) {
                self->state = FW_STATE_FLYING;
            } else if (self->age_ticks >= in->armed_timeout_ticks) {
                self->state = FW_STATE_DISARMED;
            }
            break;
        case FW_STATE_FLYING:
            if (self->age_ticks >= in->sp_timeout_ticks) {
                self->state = FW_STATE_FAILSAFE;
            }
            break;
        case FW_STATE_FAILSAFE:
            if (in->setpoint) {
                self->state = FW_STATE_FLYING;
            } else if (self->age_ticks >= in->disarm_timeout_ticks) {
                self->state = FW_STATE_DISARMED;
            }
            break;
        default:
            break;
        }
    }
    out->state = self->state;
    out->output = failsafe_output(self->state);
}
