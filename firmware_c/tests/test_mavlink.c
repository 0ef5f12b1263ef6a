/* MAVLink round trip inside C: a base-station codec built the same way (own status)
 * sends setpoints and commands to a vehicle, and decodes what it sends back. */
#include "unit.h"
#include "vehicle.h"
#include "gcs_pack.h"
#include <math.h>
#include <string.h>

static void tick(vehicle_t *v, int n)
{
    vehicle_in_t in;
    vehicle_out_t out;
    in.gyro = v3(0.0f, 0.0f, 0.0f);
    in.accel = v3(0.0f, 0.0f, 9.81f);
    in.battery_v = NAN;         /* not measured */
    in.battery_a = NAN;
    while (n-- > 0) {
        vehicle_step(v, &in, &out);
    }
}

static int send_command(vehicle_t *v, mavlink_status_t *gcs, uint16_t command, float param1)
{
    mavlink_command_long_t cmd;
    uint8_t buf[300];
    memset(&cmd, 0, sizeof cmd);
    cmd.target_system = 7; cmd.target_component = 1;
    cmd.command = command; cmd.param1 = param1;
    return vehicle_rx(v, buf, PACK(gcs, COMMAND_LONG, &cmd, buf));
}

/* a level setpoint at half thrust, packed into buf; returns its length */
static int pack_setpoint(mavlink_status_t *gcs, uint8_t *buf)
{
    mavlink_set_attitude_target_t sp;
    memset(&sp, 0, sizeof sp);
    sp.target_system = 7; sp.q[0] = 1.0f; sp.thrust = 0.5f;
    return PACK(gcs, SET_ATTITUDE_TARGET, &sp, buf);
}

/* GIVEN a vehicle WHEN it is armed, then given a setpoint (a tick after each) THEN it flies,
 * and what it sends parses as its own frames (system 7, component 1) in sequence with one
 * COMMAND_ACK accepted for the base station (255, 190) and a HEARTBEAT at each state change:
 * armed on the first tick (the arm came before it), flying on the next; the 1 Hz one is not
 * due yet */
static void testThatArmThenSetpointFliesWithAHeartbeatAtEachStateChange(int *fails)
{
    /* Fixture */
    static vehicle_t v;                 /* large: off the stack (static in a test only) */
    mavlink_status_t gcs, rx_status;
    mavlink_message_t rx_msg, msg;
    uint8_t buf[300], out[FW_TX_CAP];
    int n, i, acks = 0, hbs = 0, seq_ok = 1, last_seq = -1;
    int hb_modes[3] = {-1, -1, -1};
    memset(&gcs, 0, sizeof gcs);
    memset(&rx_status, 0, sizeof rx_status);
    vehicle_init(&v, 7);

    /* Test */
    CHECK(send_command(&v, &gcs, MAV_CMD_COMPONENT_ARM_DISARM, 1.0f) == 1);
    tick(&v, 1);
    n = pack_setpoint(&gcs, buf);
    CHECK(vehicle_rx(&v, buf, n) == 1);
    tick(&v, 1);
    n = vehicle_tx(&v, out, (int)sizeof out);

    /* Assert */
    CHECK(v.fs.state == FW_STATE_FLYING);
    CHECK(n > 0);
    for (i = 0; i < n; i++) {
        if (mavlink_frame_char_buffer(&rx_msg, &rx_status, out[i], &msg, 0) == MAVLINK_FRAMING_OK) {
            CHECK(msg.sysid == 7 && msg.compid == 1);
            seq_ok &= (int)msg.seq == last_seq + 1;
            last_seq = msg.seq;
            if (msg.msgid == MAVLINK_MSG_ID_COMMAND_ACK) {
                mavlink_command_ack_t ack;
                mavlink_msg_command_ack_decode(&msg, &ack);
                CHECK(ack.result == MAV_RESULT_ACCEPTED && ack.target_system == 255
                      && ack.target_component == 190);
                acks++;
            }
            if (msg.msgid == MAVLINK_MSG_ID_HEARTBEAT && hbs < 3) {
                hb_modes[hbs++] = (int)mavlink_msg_heartbeat_get_custom_mode(&msg);
            }
        }
    }
    CHECK(acks == 1 && hbs == 2 && seq_ok);
    CHECK(hb_modes[0] == FW_STATE_ARMED && hb_modes[1] == FW_STATE_FLYING);
}

/* GIVEN a flying vehicle WHEN a setpoint arrives with one CRC byte flipped THEN no frame is
 * taken and the bad CRC is counted */
static void testThatAFrameWithABadCrcIsCountedAndNotTaken(int *fails)
{
    /* Fixture */
    static vehicle_t v;
    mavlink_status_t gcs;
    uint8_t buf[300];
    int n, taken;
    memset(&gcs, 0, sizeof gcs);
    vehicle_init(&v, 7);
    send_command(&v, &gcs, MAV_CMD_COMPONENT_ARM_DISARM, 1.0f);
    tick(&v, 1);
    n = pack_setpoint(&gcs, buf);
    vehicle_rx(&v, buf, n);
    tick(&v, 1);
    buf[n - 1] ^= 0x55;

    /* Test */
    taken = vehicle_rx(&v, buf, n);

    /* Assert */
    CHECK(taken == 0);
    CHECK(v.mav.rx_bad_crc == 1);
}

/* GIVEN a vehicle WHEN it goes through every state (armed, flying, failsafe after 0.2 s
 * without a setpoint, terminated) THEN the HEARTBEAT sent at each change carries the state
 * as custom_mode and, as system_status, the MAV_STATE this independent table expects */
static void testThatTheHeartbeatSystemStatusFollowsEveryState(int *fails)
{
    /* Fixture */
    static const struct { int state; int status; } expected[] = {
        {FW_STATE_DISARMED, MAV_STATE_STANDBY}, {FW_STATE_ARMED, MAV_STATE_ACTIVE},
        {FW_STATE_FLYING, MAV_STATE_ACTIVE}, {FW_STATE_FAILSAFE, MAV_STATE_CRITICAL},
        {FW_STATE_TERMINATED, MAV_STATE_FLIGHT_TERMINATION},
    };
    static vehicle_t v;
    static uint8_t out[FW_TX_CAP];
    mavlink_status_t gcs, rx_status;
    mavlink_message_t rx_msg, msg;
    uint8_t buf[300];
    int seen[FW_STATE_COUNT], k, i, n;
    memset(&gcs, 0, sizeof gcs);
    memset(&rx_status, 0, sizeof rx_status);
    for (k = 0; k < FW_STATE_COUNT; k++) {
        seen[k] = -1;
    }
    vehicle_init(&v, 7);

    /* Test: one stage per state, the telemetry drained after each */
    for (k = 0; k < FW_STATE_COUNT; k++) {
        if (k == 1) {
            send_command(&v, &gcs, MAV_CMD_COMPONENT_ARM_DISARM, 1.0f);
        } else if (k == 2) {
            vehicle_rx(&v, buf, pack_setpoint(&gcs, buf));
        } else if (k == 4) {
            send_command(&v, &gcs, MAV_CMD_DO_FLIGHTTERMINATION, 1.0f);
        }
        tick(&v, k == 3 ? FW_RATE_HZ / 5 : 1);
        while ((n = vehicle_tx(&v, out, (int)sizeof out)) > 0) {
            for (i = 0; i < n; i++) {
                if (mavlink_frame_char_buffer(&rx_msg, &rx_status, out[i], &msg, 0) == MAVLINK_FRAMING_OK
                    && msg.msgid == MAVLINK_MSG_ID_HEARTBEAT) {
                    uint32_t mode = mavlink_msg_heartbeat_get_custom_mode(&msg);
                    if (mode < FW_STATE_COUNT) {
                        seen[mode] = mavlink_msg_heartbeat_get_system_status(&msg);
                    }
                }
            }
        }
    }

    /* Assert */
    CHECK(v.fs.state == FW_STATE_TERMINATED);
    for (k = 0; k < (int)(sizeof expected / sizeof expected[0]); k++) {
        CHECK(seen[expected[k].state] == expected[k].status);
    }
}

static const uint8_t KEY[32] = {1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16,
                                 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32};

/* a vehicle signing with KEY, and a base station status that signs with it too */
static void fixture_signing(vehicle_t *v, mavlink_status_t *gcs, mavlink_signing_t *gcs_signing)
{
    vehicle_init(v, 7);
    vehicle_set_signing_key(v, KEY, 1000);
    memset(gcs, 0, sizeof *gcs);
    memset(gcs_signing, 0, sizeof *gcs_signing);
    memcpy(gcs_signing->secret_key, KEY, 32);
    gcs_signing->flags = MAVLINK_SIGNING_FLAG_SIGN_OUTGOING;
    gcs_signing->timestamp = 2000;
    gcs->signing = gcs_signing;
}

/* GIVEN a signing vehicle WHEN one read holds a good signed HEARTBEAT and then a signed frame
 * of an id this dialect does not know THEN the unknown frame is ignored (its CRC cannot be
 * checked), not counted as a bad CRC: it is classified by its own id, which the parser has
 * not yet copied out when it reports a signed frame's CRC (the copy still held the
 * HEARTBEAT, a known id) */
static void testThatASignedFrameOfAnUnknownIdIsIgnoredNotABadCrc(int *fails)
{
    /* Fixture */
    static vehicle_t v;
    mavlink_status_t gcs;
    mavlink_signing_t gcs_signing;
    mavlink_heartbeat_t hb;
    uint8_t buf[300];
    /* v2, 1 byte of payload, signed, seq 0, from 255/190, msgid 0x7F7F7F (none in common.xml),
     * any CRC, a 13-byte signature; no byte of it is a start byte (0xFD, or v1's 0xFE) */
    static const uint8_t unknown[] = {0xFD, 1, MAVLINK_IFLAG_SIGNED, 0, 0, 255, 190, 0x7F, 0x7F, 0x7F,
                                      0x00, 0x12, 0x34, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0};
    int n;
    fixture_signing(&v, &gcs, &gcs_signing);
    memset(&hb, 0, sizeof hb);
    hb.type = MAV_TYPE_GCS;
    n = PACK(&gcs, HEARTBEAT, &hb, buf);
    memcpy(buf + n, unknown, sizeof unknown);

    /* Test */
    vehicle_rx(&v, buf, n + (int)sizeof unknown);

    /* Assert */
    CHECK(v.mav.rx_frames == 1);                 /* the HEARTBEAT */
    CHECK(v.mav.rx_bad_crc == 0);
    CHECK(v.mav.rx_ignored >= 1);
}

/* GIVEN a signing vehicle WHEN a signed arm command arrives with a CRC byte flipped THEN
 * nothing is armed and one bad CRC is counted, once: the parser is not left waiting for the
 * bad frame's signature while its bytes are re-scanned (the re-scan starts afresh) */
static void testThatASignedFrameWithABadCrcIsCountedOnce(int *fails)
{
    /* Fixture */
    static vehicle_t v;
    mavlink_status_t gcs;
    mavlink_signing_t gcs_signing;
    mavlink_command_long_t cmd;
    uint8_t buf[300];
    int n;
    fixture_signing(&v, &gcs, &gcs_signing);
    memset(&cmd, 0, sizeof cmd);
    cmd.target_system = 7; cmd.target_component = 1;
    cmd.command = MAV_CMD_COMPONENT_ARM_DISARM; cmd.param1 = 1.0f;
    n = PACK(&gcs, COMMAND_LONG, &cmd, buf);
    buf[n - MAVLINK_SIGNATURE_BLOCK_LEN - 1] ^= 0x55;     /* the CRC's high byte */

    /* Test */
    vehicle_rx(&v, buf, n);
    tick(&v, 1);

    /* Assert */
    CHECK(v.fs.state == FW_STATE_DISARMED);
    CHECK(v.mav.rx_bad_crc == 1);
    CHECK(v.mav.rx_ignored == 0 && v.mav.rx_dropped == 0 && v.mav.rx_bad_signature == 0);
}

/* GIVEN the world ENU identity (body x east) WHEN converted to NED and back THEN it is yaw
 * +90 deg there, q = (c, 0, 0, s), and the identity again (either sign) */
static void testThatTheEnuIdentityIsYawNinetyInNedAndBack(int *fails)
{
    /* Fixture, Test */
    quat_t q = mav_q_enu_to_ned(q_identity());
    quat_t back = mav_q_ned_to_enu(q);
    float sgn = q.w < 0.0f ? -1.0f : 1.0f;

    /* Assert */
    CHECK_NEAR(sgn * q.w, 0.70710678, 1e-6);
    CHECK_NEAR(sgn * q.z, 0.70710678, 1e-6);
    CHECK_NEAR(fabs(back.w), 1.0, 1e-6);
}

int main(void)
{
    int fails = 0;
    RUN(testThatArmThenSetpointFliesWithAHeartbeatAtEachStateChange);
    RUN(testThatAFrameWithABadCrcIsCountedAndNotTaken);
    RUN(testThatTheHeartbeatSystemStatusFollowsEveryState);
    RUN(testThatASignedFrameOfAnUnknownIdIsIgnoredNotABadCrc);
    RUN(testThatASignedFrameWithABadCrcIsCountedOnce);
    RUN(testThatTheEnuIdentityIsYawNinetyInNedAndBack);
    return fails != 0;
}
