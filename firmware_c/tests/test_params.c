/* The generated parameter table (core/params.c from microswarm/onboard.toml). */
#include "unit.h"
#include "params.h"
#include "airframe_gen.h"
#include <string.h>

/* GIVEN the defaults WHEN each writable one is written back THEN it is accepted: every
 * default lies in its own range (an airframe-derived one too, which the TOML loader can
 * only check against an airframe); a read-only one is refused */
static void testThatEveryDefaultLiesInItsOwnRange(int *fails)
{
    /* Fixture */
    fw_params_t p;
    int i;
    params_defaults(&p);

    /* Test, Assert: one row at a time */
    for (i = 0; i < params_count(); i++) {
        if (params_writable(i)) {
            CHECK(params_get(&p, i) == params_default(i));
            CHECK(params_set(&p, i, params_default(i)) == 0);
        } else {
            CHECK(params_set(&p, i, params_default(i)) == -1);
        }
    }
}

/* GIVEN the defaults WHEN the gains are read from the struct, and one is written by name
 * THEN they are the airframe's and the write lands in its member (the table's offsets land
 * in the members the step functions read) */
static void testThatTheTableOffsetsLandInTheMembersTheStepFunctionsRead(int *fails)
{
    /* Fixture */
    static const float kr[3] = AIRFRAME_ATTITUDE_KR;
    fw_params_t p;
    int rc;
    params_defaults(&p);

    /* Test */
    rc = params_set(&p, params_index("EST_ACC_MOCAP"), 0.5f);

    /* Assert */
    CHECK(p.att.kr.x == kr[0] && p.att.kr.y == kr[1] && p.att.kr.z == kr[2]);
    CHECK(params_get(&p, params_index("EST_KP")) == p.est.kp);
    CHECK(rc == 0);
    CHECK(p.est.acc_mocap == 0.5f);
}

/* GIVEN the defaults WHEN a value above a parameter's maximum is written THEN it is refused
 * (-2) and the value in force stays */
static void testThatAWriteAboveTheMaximumIsRefused(int *fails)
{
    /* Fixture */
    fw_params_t p;
    float before;
    params_defaults(&p);
    before = p.est.acc_mocap;

    /* Test */
    int rc = params_set(&p, params_index("EST_ACC_MOCAP"), 1.5f);   /* above max 1 */

    /* Assert */
    CHECK(rc == -2);
    CHECK(p.est.acc_mocap == before);
}

/* GIVEN the table WHEN a name it does not hold is looked up THEN its index is -1 */
static void testThatAnUnknownNameHasNoIndex(int *fails)
{
    /* Fixture, Test, Assert */
    CHECK(params_index("NO_SUCH") == -1);
}

int main(void)
{
    int fails = 0;
    RUN(testThatEveryDefaultLiesInItsOwnRange);
    RUN(testThatTheTableOffsetsLandInTheMembersTheStepFunctionsRead);
    RUN(testThatAWriteAboveTheMaximumIsRefused);
    RUN(testThatAnUnknownNameHasNoIndex);
    return fails != 0;
}
