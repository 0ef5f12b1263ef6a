#include "bench_tick.h"
#include "gcs_pack.h"
#include <string.h>

void bench_init(bench_t *b)
{
    mavlink_status_t gcs;
    mavlink_command_long_t cmd;
    mavlink_set_attitude_target_t sp;
    vehicle_out_t out;
    uint8_t buf[MAVLINK_MAX_PACKET_LEN];
    int n;
    memset(b, 0, sizeof *b);
    memset(&gcs, 0, sizeof gcs);
    vehicle_init(&b->v, 1);
    memset(&cmd, 0, sizeof cmd);
    cmd.target_system = 1;
    cmd.command = MAV_CMD_COMPONENT_ARM_DISARM;
    cmd.param1 = 1.0f;
    n = gcs_pack(&gcs, MAVLINK_MSG_ID_COMMAND_LONG, &cmd, MAVLINK_MSG_ID_COMMAND_LONG_LEN,
             MAVLINK_MSG_ID_COMMAND_LONG_MIN_LEN, MAVLINK_MSG_ID_COMMAND_LONG_CRC, buf);
    vehicle_rx(&b->v, buf, n);
    /* a 0.1 rad roll target with body rates: every branch of eq. 6 does work */
    memset(&sp, 0, sizeof sp);
    sp.target_system = 1;
    sp.q[0] = 0.99875f; sp.q[1] = 0.04998f;
    sp.body_roll_rate = 0.5f; sp.body_pitch_rate = -0.2f; sp.body_yaw_rate = 0.1f;
    sp.thrust = 0.47f;
    b->frame_len = gcs_pack(&gcs, MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, &sp,
                        MAVLINK_MSG_ID_SET_ATTITUDE_TARGET_LEN,
                        MAVLINK_MSG_ID_SET_ATTITUDE_TARGET_MIN_LEN,
                        MAVLINK_MSG_ID_SET_ATTITUDE_TARGET_CRC, b->frame);
    b->in.gyro = v3(0.01f, -0.02f, 0.005f);
    b->in.accel = v3(0.1f, -0.05f, 9.78f);
    b->in.battery_v = 7.6f;           /* a pack under hover load: SYS_STATUS estimates its charge */
    b->in.battery_a = 1.9f;
    vehicle_step(&b->v, &b->in, &out);
}

void bench_tick(bench_t *b)
{
    vehicle_out_t out;
    vehicle_rx(&b->v, b->frame, b->frame_len);
    vehicle_step(&b->v, &b->in, &out);
    vehicle_tx(&b->v, b->sink, (int)sizeof b->sink);
    b->rotor_sum += out.rotor_speed[0] + out.rotor_speed[1] + out.rotor_speed[2] + out.rotor_speed[3];
}
