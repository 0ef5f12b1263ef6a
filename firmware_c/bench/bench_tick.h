/* One benchmark tick, shared by the host (callgrind) and the Cortex-M3 (qemu) benches:
 * one SET_ATTITUDE_TARGET frame parsed, then a full vehicle_step (estimator, failsafe,
 * attitude controller, mixer, telemetry), then the tx buffer drained. */
#ifndef BENCH_TICK_H
#define BENCH_TICK_H
#include "vehicle.h"

typedef struct {
    vehicle_t v;
    uint8_t frame[MAVLINK_MAX_PACKET_LEN];
    int frame_len;
    uint8_t sink[FW_TX_CAP];
    vehicle_in_t in;
    float rotor_sum;          /* keeps the outputs live */
} bench_t;

void bench_init(bench_t *b);
void bench_tick(bench_t *b);

#endif
