/* The failsafe state machine (core/failsafe.c), one test per transition of README "State
 * machine and failsafe timings"; the timeouts are those of the defaults (0.2 s, 1 s, 1 s),
 * distinct enough that a transition on the wrong timer fails its tick count. */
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

/* a vehicle armed, then given one valid setpoint: FLYING */
static void fixture_flying(failsafe_t *fs, failsafe_out_t *o)
{
    failsafe_init(fs);
    step_with(fs, 1, 0, 0, 0, o);
    step_with(fs, 0, 0, 0, 1, o);
}

/* GIVEN a disarmed vehicle WHEN it is armed and then gets no setpoint THEN it idles, and
 * disarms after FS_ARMED_TO (1.0 s) */
static void testThatArmedWithoutASetpointDisarmsAfterTheArmedTimeout(int *fails)
{
    /* Fixture */
    failsafe_t fs;
    failsafe_out_t o;
    int ticks;
    failsafe_init(&fs);

    /* Test */
    step_with(&fs, 1, 0, 0, 0, &o);
    CHECK(o.state == FW_STATE_ARMED && o.output == FS_OUT_IDLE);
    ticks = ticks_to_change(&fs, 2000);

    /* Assert */
    CHECK(ticks == FW_RATE_HZ);                              /* 1.0 s armed, no setpoint */
    CHECK(fs.state == FW_STATE_DISARMED);
}

/* GIVEN an armed vehicle WHEN a valid setpoint comes and then none THEN it flies the
 * setpoint, and enters FAILSAFE after FS_SP_TIMEOUT (0.2 s) */
static void testThatFlyingWithoutASetpointEntersFailsafeAfterTheSetpointTimeout(int *fails)
{
    /* Fixture */
    failsafe_t fs;
    failsafe_out_t o;
    int ticks;
    failsafe_init(&fs);
    step_with(&fs, 1, 0, 0, 0, &o);

    /* Test */
    step_with(&fs, 0, 0, 0, 1, &o);
    CHECK(o.state == FW_STATE_FLYING && o.output == FS_OUT_SETPOINT);
    ticks = ticks_to_change(&fs, 2000);

    /* Assert */
    CHECK(ticks == FW_RATE_HZ / 5);                          /* 0.2 s */
    CHECK(fs.state == FW_STATE_FAILSAFE);
}

/* GIVEN a vehicle in FAILSAFE WHEN a valid setpoint comes THEN it flies again */
static void testThatAValidSetpointInFailsafeResumesFlying(int *fails)
{
    /* Fixture */
    failsafe_t fs;
    failsafe_out_t o;
    fixture_flying(&fs, &o);
    ticks_to_change(&fs, 2000);

    /* Test */
    step_with(&fs, 0, 0, 0, 1, &o);

    /* Assert */
    CHECK(o.state == FW_STATE_FLYING);
}

/* GIVEN a vehicle that resumed flying WHEN no setpoint follows THEN it enters FAILSAFE
 * after 0.2 s and disarms FS_DISARM_TO (1.0 s) after the last setpoint, not after entering
 * FAILSAFE (a timer restarted there would take 1.2 s) */
static void testThatFailsafeDisarmsAfterTheDisarmTimeoutSinceTheLastSetpoint(int *fails)
{
    /* Fixture */
    failsafe_t fs;
    failsafe_out_t o;
    int to_failsafe, to_disarmed;
    fixture_flying(&fs, &o);
    ticks_to_change(&fs, 2000);
    step_with(&fs, 0, 0, 0, 1, &o);

    /* Test */
    to_failsafe = ticks_to_change(&fs, 2000);
    to_disarmed = ticks_to_change(&fs, 2000);

    /* Assert */
    CHECK(to_failsafe == FW_RATE_HZ / 5);
    CHECK(to_disarmed == FW_RATE_HZ - FW_RATE_HZ / 5);      /* 1.0 s in all */
    CHECK(fs.state == FW_STATE_DISARMED);
}

/* GIVEN an armed vehicle WHEN it is terminated THEN the rotors stop, and neither an arm
 * request with a setpoint nor a disarm request leaves TERMINATED */
static void testThatTerminationLatchesAgainstArmAndDisarm(int *fails)
{
    /* Fixture */
    failsafe_t fs;
    failsafe_out_t o;
    failsafe_init(&fs);
    step_with(&fs, 1, 0, 0, 0, &o);

    /* Test */
    step_with(&fs, 0, 0, 1, 1, &o);
    CHECK(o.state == FW_STATE_TERMINATED && o.output == FS_OUT_OFF);
    step_with(&fs, 1, 0, 0, 1, &o);
    CHECK(o.state == FW_STATE_TERMINATED && o.output == FS_OUT_OFF);
    step_with(&fs, 0, 1, 0, 0, &o);

    /* Assert */
    CHECK(o.state == FW_STATE_TERMINATED);
}

/* GIVEN a terminated vehicle WHEN it is reset (failsafe_init, fw_reset) THEN it is DISARMED */
static void testThatAResetClearsTermination(int *fails)
{
    /* Fixture */
    failsafe_t fs;
    failsafe_out_t o;
    failsafe_init(&fs);
    step_with(&fs, 1, 0, 0, 0, &o);
    step_with(&fs, 0, 0, 1, 1, &o);

    /* Test */
    failsafe_init(&fs);

    /* Assert */
    CHECK(fs.state == FW_STATE_DISARMED);
}

int main(void)
{
    int fails = 0;
    RUN(testThatArmedWithoutASetpointDisarmsAfterTheArmedTimeout);
    RUN(testThatFlyingWithoutASetpointEntersFailsafeAfterTheSetpointTimeout);
    RUN(testThatAValidSetpointInFailsafeResumesFlying);
    RUN(testThatFailsafeDisarmsAfterTheDisarmTimeoutSinceTheLastSetpoint);
    RUN(testThatTerminationLatchesAgainstArmAndDisarm);
    RUN(testThatAResetClearsTermination);
    return fails != 0;
}
