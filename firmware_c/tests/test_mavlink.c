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

static void test_round_trip(int *fails)
{
    static vehicle_t v;                 /* large: off the stack (static in a test only) */
    mavlink_status_t gcs, rx_status;
    mavlink_message_t rx_msg, msg;
    mavlink_command_long_t cmd;
    mavlink_set_attitude_target_t sp;
    uint8_t buf[300], out[FW_TX_CAP];
    int n, i, acks = 0, hbs = 0, seq_ok = 1, last_seq = -1;
    int hb_modes[3] = {-1, -1, -1};

    memset(&gcs, 0, sizeof gcs);
    memset(&rx_status, 0, sizeof rx_status);
    vehicle_init(&v, 7);
    memset(&cmd, 0, sizeof cmd);
    cmd.target_system = 7; cmd.target_component = 1;
    cmd.command = MAV_CMD_COMPONENT_ARM_DISARM; cmd.param1 = 1.0f;
    n = PACK(&gcs, COMMAND_LONG, &cmd, buf);
    CHECK(vehicle_rx(&v, buf, n) == 1);
    tick(&v, 1);
    memset(&sp, 0, sizeof sp);
    sp.target_system = 7; sp.q[0] = 1.0f; sp.thrust = 0.5f;
    n = PACK(&gcs, SET_ATTITUDE_TARGET, &sp, buf);
    CHECK(vehicle_rx(&v, buf, n) == 1);
    tick(&v, 1);
    CHECK(v.fs.state == FW_STATE_FLYING);
    buf[n - 1] ^= 0x55;                     /* bad CRC */
    CHECK(vehicle_rx(&v, buf, n) == 0);
    CHECK(v.mav.rx_bad_crc == 1);

    n = vehicle_tx(&v, out, (int)sizeof out);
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
    /* a HEARTBEAT on the first tick (armed already: the arm command came before it) and
     * one at once on the next state change, flying; the 1 Hz one is not due yet */
    CHECK(acks == 1 && hbs == 2 && seq_ok);
    CHECK(hb_modes[0] == FW_STATE_ARMED && hb_modes[1] == FW_STATE_FLYING);
}

static void test_frame_conversion(int *fails)
{
    /* ENU identity = body x east: in NED that is yaw +90 deg, q = (c, 0, 0, s) */
    quat_t q = mav_q_enu_to_ned(q_identity());
    quat_t back = mav_q_ned_to_enu(q);
    float sgn = q.w < 0.0f ? -1.0f : 1.0f;
    CHECK_NEAR(sgn * q.w, 0.70710678, 1e-6);
    CHECK_NEAR(sgn * q.z, 0.70710678, 1e-6);
    CHECK_NEAR(fabs(back.w), 1.0, 1e-6);
}

int main(void)
{
    int fails = 0;
    RUN(test_round_trip);
    RUN(test_frame_conversion);
    return fails != 0;
}
