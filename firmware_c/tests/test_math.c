/* Quaternions (core/fw_math.c) and the e_R of eq. 6 (core/att_ctrl.c). */
#include "unit.h"
#include "fw_math.h"
#include "att_ctrl.h"

#define HALF_PI 1.57079633f

/* GIVEN 90 deg about x and 90 deg about y (both body axes) WHEN multiplied in both orders
 * THEN each order rotates x where the matrix product says; these do not commute, so a
 * reversed product order or a transposed R cannot coincidentally pass. */
static void testThatTheQuaternionProductAppliesTheRightFactorFirst(int *fails)
{
    /* Fixture */
    quat_t qx = q_from_rotvec(v3(HALF_PI, 0.0f, 0.0f));
    quat_t qy = q_from_rotvec(v3(0.0f, HALF_PI, 0.0f));
    quat_t q;
    vec3_t v, v_other, v_inv;
    mat3_t r;

    /* Test */
    q = q_mul(qx, qy);                      /* apply qy in the body, then qx */
    v = q_rotate(q, v3(1.0f, 0.0f, 0.0f));
    r = q_to_mat(q);
    v_other = q_rotate(q_mul(qy, qx), v3(1.0f, 0.0f, 0.0f));
    v_inv = q_rotate_inv(q, v3(0.0f, 1.0f, 0.0f));

    /* Assert */
    /* Ry(90) x = -z; Rx(90)(-z) = +y */
    CHECK_NEAR(v.x, 0.0, 1e-6); CHECK_NEAR(v.y, 1.0, 1e-6); CHECK_NEAR(v.z, 0.0, 1e-6);
    CHECK_NEAR(v_other.x, 0.0, 1e-6); CHECK_NEAR(v_other.z, -1.0, 1e-6);   /* the other order differs */
    /* matrix agrees with the rotation, column 0 is R x */
    CHECK_NEAR(r.m[0][0], 0.0, 1e-6); CHECK_NEAR(r.m[1][0], 1.0, 1e-6); CHECK_NEAR(r.m[2][0], 0.0, 1e-6);
    CHECK_NEAR(v_inv.x, 1.0, 1e-6);
}

/* GIVEN a zero and a NaN quaternion, and a zero rotation vector WHEN normalized or converted
 * THEN each is the identity (never NaN into the controller) */
static void testThatAZeroOrNanQuaternionNormalizesToTheIdentity(int *fails)
{
    /* Fixture */
    quat_t z = {0.0f, 0.0f, 0.0f, 0.0f};
    quat_t n = {NAN, 0.0f, 0.0f, 0.0f};

    /* Test */
    quat_t nz = q_normalize(z), nn = q_normalize(n), r0 = q_from_rotvec(v3(0.0f, 0.0f, 0.0f));

    /* Assert */
    CHECK(nz.w == 1.0f);
    CHECK(nn.w == 1.0f);
    CHECK_NEAR(r0.w, 1.0, 0.0);
}

/* eq. 6 at a 90 deg yaw error, gains (1, 2, 3) about b1, b2, b3: distinct, so a gain on the
 * wrong axis fails */
static att_ctrl_in_t yaw_error_fixture(void)
{
    att_ctrl_in_t in;
    in.q = q_from_rotvec(v3(0.0f, 0.0f, HALF_PI));
    in.q_des = q_identity();
    in.w = v3(0.0f, 0.0f, 0.0f);
    in.w_des = v3(0.0f, 0.0f, 0.0f);
    in.rate_only = 0;
    in.gains.kr = v3(1.0f, 2.0f, 3.0f);
    in.gains.kw = v3(1.0f, 1.0f, 1.0f);
    return in;
}

/* GIVEN a 90 deg yaw error WHEN eq. 6 runs THEN e_R is sin(90 deg) = 1 about b3 and the
 * moment is -K_R,z e_R,z */
static void testThatANinetyDegreeYawErrorGivesAUnitErrorAboutB3(int *fails)
{
    /* Fixture */
    att_ctrl_t s = {0};
    att_ctrl_in_t in = yaw_error_fixture();
    att_ctrl_out_t out;

    /* Test */
    att_ctrl_step(&s, &in, &out);

    /* Assert */
    CHECK_NEAR(out.e_r.z, 1.0, 1e-6);
    CHECK_NEAR(out.moments.z, -3.0, 1e-6);
}

/* GIVEN the same yaw error with the attitude's quaternion negated (the same rotation) WHEN
 * eq. 6 runs THEN the moment is the same */
static void testThatAntipodalQuaternionsGiveTheSameMoment(int *fails)
{
    /* Fixture */
    att_ctrl_t s = {0};
    att_ctrl_in_t in = yaw_error_fixture();
    att_ctrl_out_t out, out2;
    att_ctrl_step(&s, &in, &out);
    in.q.w = -in.q.w; in.q.x = -in.q.x; in.q.y = -in.q.y; in.q.z = -in.q.z;

    /* Test */
    att_ctrl_step(&s, &in, &out2);

    /* Assert */
    CHECK_NEAR(out2.moments.z, out.moments.z, 1e-7);
}

/* GIVEN the vehicle at the target attitude turning at the feed-forward rates WHEN eq. 6
 * runs THEN the moment is zero */
static void testThatTrackingTheTargetAtTheFeedForwardRatesGivesNoMoment(int *fails)
{
    /* Fixture */
    att_ctrl_t s = {0};
    att_ctrl_in_t in = yaw_error_fixture();
    att_ctrl_out_t out;
    in.q = in.q_des = q_from_rotvec(v3(0.3f, -0.2f, 1.0f));
    in.w = in.w_des = v3(1.0f, 2.0f, 3.0f);

    /* Test */
    att_ctrl_step(&s, &in, &out);

    /* Assert */
    CHECK_NEAR(v3_norm(out.moments), 0.0, 1e-5);
}

int main(void)
{
    int fails = 0;
    RUN(testThatTheQuaternionProductAppliesTheRightFactorFirst);
    RUN(testThatAZeroOrNanQuaternionNormalizesToTheIdentity);
    RUN(testThatANinetyDegreeYawErrorGivesAUnitErrorAboutB3);
    RUN(testThatAntipodalQuaternionsGiveTheSameMoment);
    RUN(testThatTrackingTheTargetAtTheFeedForwardRatesGivesNoMoment);
    return fails != 0;
}
