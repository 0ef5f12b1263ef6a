#include "unit.h"
#include "failsafe.h"
#include "fw_config.h"

static failsafe_in_t idle_in(void)
{
    failsafe_in_t in = {0};
    in.sp_timeout_ticks = (uint32_t)(0.2f * FW_RATE_HZ + 0.5f);
    in.disarm_timeout_ticks = FW_RATE_HZ;
    in.armed_timeout_ticks = FW_RATE_HZ;
    return in;
}

/* ticks until the state changes, the changing tick included */
static int ticks_to_change(failsafe_t *fs, int limit)
{
    failsafe_in_t in = idle_in();
    failsafe_out_t out;
    fw_state_t s0 = fs->state;
    int k;
    for (k = 1; k <= limit; k++) {
        failsafe_step(fs, &in, &out);
        if (out.state != s0) {
            return k;
        }
    }
    return -1;
}

static void step_with(failsafe_t *fs, int arm, int disarm, int term, int sp, failsafe_out_t *out)
{
    failsafe_in_t in = idle_in();
    in.arm = arm; in.disarm = disarm; in.terminate = term; in.setpoint = sp;
    failsafe_step(fs, &in, out);
}

static void test_timings(int *fails)
{
    failsafe_t fs;
    failsafe_out_t o;
    failsafe_init(&fs);
    step_with(&fs, 1, 0, 0, 0, &o);
    CHECK(o.state == FW_STATE_ARMED && o.output == FS_OUT_IDLE);
    CHECK(ticks_to_change(&fs, 2000) == FW_RATE_HZ);         /* 1.0 s armed, no setpoint */
    CHECK(fs.state == FW_STATE_DISARMED);
    step_with(&fs, 1, 0, 0, 0, &o);
    step_with(&fs, 0, 0, 0, 1, &o);
    CHECK(o.state == FW_STATE_FLYING && o.output == FS_OUT_SETPOINT);
    CHECK(ticks_to_change(&fs, 2000) == FW_RATE_HZ / 5);     /* 0.2 s */
    CHECK(fs.state == FW_STATE_FAILSAFE);
    step_with(&fs, 0, 0, 0, 1, &o);
    CHECK(o.state == FW_STATE_FLYING);
    CHECK(ticks_to_change(&fs, 2000) == FW_RATE_HZ / 5);
    CHECK(ticks_to_change(&fs, 2000) == FW_RATE_HZ - FW_RATE_HZ / 5);   /* 1.0 s in all */
    CHECK(fs.state == FW_STATE_DISARMED);
}

static void test_termination_latches(int *fails)
{
    failsafe_t fs;
    failsafe_out_t o;
    failsafe_init(&fs);
    step_with(&fs, 1, 0, 0, 0, &o);
    step_with(&fs, 0, 0, 1, 1, &o);
    CHECK(o.state == FW_STATE_TERMINATED && o.output == FS_OUT_OFF);
    step_with(&fs, 1, 0, 0, 1, &o);
    CHECK(o.state == FW_STATE_TERMINATED && o.output == FS_OUT_OFF);
    step_with(&fs, 0, 1, 0, 0, &o);
    CHECK(o.state == FW_STATE_TERMINATED);
    failsafe_init(&fs);
    CHECK(fs.state == FW_STATE_DISARMED);
}

int main(void)
{
    int fails = 0;
    RUN(test_timings);
    RUN(test_termination_latches);
    return fails != 0;
}
