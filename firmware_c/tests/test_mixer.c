/* The mixer (core/mixer.c): the inverse of eq. 2 and its saturation policy (yaw given up
 * first, then collective thrust, roll/pitch last), checked by mapping its rotor speeds back
 * through the airframe's allocation matrix A of eq. 2 (u = A w^2). */
#include "unit.h"
#include "mixer.h"
#include "airframe_gen.h"

static const float A[4][4] = AIRFRAME_ALLOCATION;

static float u_of(const float w[4], int row)
{
    return A[row][0] * w[0] * w[0] + A[row][1] * w[1] * w[1] + A[row][2] * w[2] * w[2]
           + A[row][3] * w[3] * w[3];
}

static mixer_out_t mix(float thrust, float mx, float my, float mz)
{
    mixer_t m = {0};
    mixer_in_t in;
    mixer_out_t out;
    in.thrust = thrust;
    in.moments = v3(mx, my, mz);
    mixer_step(&m, &in, &out);
    return out;
}

/* GIVEN hover thrust and small moments of three different sizes WHEN mixed THEN nothing
 * clips and A w^2 gives back each of the four inputs (a swapped row fails) */
static void testThatHoverWithSmallMomentsIsMixedExactly(int *fails)
{
    /* Fixture */
    float hover = AIRFRAME_MASS_KG * AIRFRAME_GRAVITY;

    /* Test */
    mixer_out_t o = mix(hover, 1e-3f, -5e-4f, 1e-4f);

    /* Assert */
    CHECK(!o.clipped);
    CHECK_NEAR(u_of(o.rotor_speed, 0), hover, 1e-5);
    CHECK_NEAR(u_of(o.rotor_speed, 1), 1e-3, 1e-7);
    CHECK_NEAR(u_of(o.rotor_speed, 2), -5e-4, 1e-7);
    CHECK_NEAR(u_of(o.rotor_speed, 3), 1e-4, 1e-8);
}

/* GIVEN hover thrust, a roll moment and a yaw moment too large together WHEN mixed THEN
 * yaw is the first thing given up: roll and thrust stay exact */
static void testThatYawIsGivenUpFirst(int *fails)
{
    /* Fixture */
    float hover = AIRFRAME_MASS_KG * AIRFRAME_GRAVITY;

    /* Test */
    mixer_out_t o = mix(hover, 5e-3f, 0.0f, 0.05f);

    /* Assert */
    CHECK(o.clipped);
    CHECK(o.yaw_scale < 1.0f && o.yaw_scale > 0.0f);
    CHECK_NEAR(u_of(o.rotor_speed, 0), hover, 1e-4);
    CHECK_NEAR(u_of(o.rotor_speed, 1), 5e-3, 1e-6);
}

/* GIVEN full thrust and a roll moment WHEN mixed THEN thrust is given up before roll */
static void testThatThrustIsGivenUpBeforeRoll(int *fails)
{
    /* Fixture, Test */
    mixer_out_t o = mix(AIRFRAME_MAX_THRUST_N, 0.02f, 0.0f, 0.0f);

    /* Assert */
    CHECK(o.clipped);
    CHECK_NEAR(u_of(o.rotor_speed, 1), 0.02, 2e-5);
    CHECK(u_of(o.rotor_speed, 0) < AIRFRAME_MAX_THRUST_N);
}

/* GIVEN zero thrust and no moment WHEN mixed THEN every rotor idles at w_min */
static void testThatZeroThrustIdlesEveryRotorAtTheFloor(int *fails)
{
    /* Fixture, Test */
    mixer_out_t o = mix(0.0f, 0.0f, 0.0f, 0.0f);
    int i;

    /* Assert */
    for (i = 0; i < 4; i++) {
        CHECK_NEAR(o.rotor_speed[i], AIRFRAME_ROTOR_SPEED_MIN, 1e-3);
    }
}

/* GIVEN roll and pitch moments too large on their own WHEN mixed THEN they are scaled
 * together (their ratio kept, -2) and every rotor stays within [w_min, w_max] */
static void testThatRollAndPitchTooLargeAloneAreScaledTogetherWithinTheLimits(int *fails)
{
    /* Fixture, Test */
    mixer_out_t o = mix(0.7f, 1.0f, -0.5f, 0.0f);
    int i;

    /* Assert */
    CHECK(o.clipped && o.rp_scale < 1.0f);
    for (i = 0; i < 4; i++) {
        CHECK(o.rotor_speed[i] >= AIRFRAME_ROTOR_SPEED_MIN - 1e-3f);
        CHECK(o.rotor_speed[i] <= AIRFRAME_ROTOR_SPEED_MAX + 1e-3f);
    }
    CHECK_NEAR(u_of(o.rotor_speed, 1) / u_of(o.rotor_speed, 2), -2.0, 1e-3);
}

/* GIVEN a NaN moment WHEN mixed THEN the rotors idle and the mix reports clipping */
static void testThatANanMomentIdlesAndIsReportedAsClipped(int *fails)
{
    /* Fixture, Test */
    mixer_out_t o = mix(0.7f, NAN, 0.0f, 0.0f);

    /* Assert */
    CHECK(o.clipped && o.rotor_speed[0] == AIRFRAME_ROTOR_SPEED_MIN);
}

int main(void)
{
    int fails = 0;
    RUN(testThatHoverWithSmallMomentsIsMixedExactly);
    RUN(testThatYawIsGivenUpFirst);
    RUN(testThatThrustIsGivenUpBeforeRoll);
    RUN(testThatZeroThrustIdlesEveryRotorAtTheFloor);
    RUN(testThatRollAndPitchTooLargeAloneAreScaledTogetherWithinTheLimits);
    RUN(testThatANanMomentIdlesAndIsReportedAsClipped);
    return fails != 0;
}
