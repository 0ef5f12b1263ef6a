/* The generated parameter table (core/params.c from microswarm/onboard.toml). */
#include "unit.h"
#include "params.h"
#include "airframe_gen.h"
#include <string.h>

/* GIVEN the defaults WHEN each writable one is written back THEN it is accepted: every
 * default lies in its own range (an airframe-derived one too, which the TOML loader can
 * only check against an airframe) */
static void test_defaults_in_range(int *fails)
{
    fw_params_t p;
    int i;
    params_defaults(&p);
    for (i = 0; i < params_count(); i++) {
        if (params_writable(i)) {
            CHECK(params_get(&p, i) == params_default(i));
            CHECK(params_set(&p, i, params_default(i)) == 0);
        } else {
            CHECK(params_set(&p, i, params_default(i)) == -1);
        }
    }
}

/* GIVEN the defaults WHEN the gains are read from the struct THEN they are the airframe's
 * (the table's offsets land in the members the step functions read) */
static void test_gains_land_in_their_members(int *fails)
{
    static const float kr[3] = AIRFRAME_ATTITUDE_KR;
    fw_params_t p;
    params_defaults(&p);
    CHECK(p.att.kr.x == kr[0] && p.att.kr.y == kr[1] && p.att.kr.z == kr[2]);
    CHECK(params_get(&p, params_index("EST_KP")) == p.est.kp);
    CHECK(params_set(&p, params_index("EST_ACC_MOCAP"), 0.5f) == 0);
    CHECK(p.est.acc_mocap == 0.5f);
    CHECK(params_set(&p, params_index("EST_ACC_MOCAP"), 1.5f) == -2);   /* above max 1 */
    CHECK(params_index("NO_SUCH") == -1);
}

int main(void)
{
    int fails = 0;
    RUN(test_defaults_in_range);
    RUN(test_gains_land_in_their_members);
    return fails != 0;
}
