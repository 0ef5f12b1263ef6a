/*
 * Host (loopback) app: a fleet of vehicles stepped together, for the cffi binding.
 *
 * This header is parsed by cffi's cdef as well as by the C compiler, so it holds
 * plain declarations only: no macros, no includes besides the two below.
 * Frames: world ENU, body FLU, as in the core. Units SI.
 * Memory: the caller allocates fw_fleet_size(n) bytes (16-byte aligned) and owns them.
 */
#ifndef SIM_API_H
#define SIM_API_H
#include <stddef.h>
#include <stdint.h>

typedef struct {
    int32_t state;              /* fw_state: 0 disarmed, 1 armed, 2 flying, 3 failsafe, 4 terminated */
    float q_est[4];             /* estimated attitude, w x y z, body FLU to world ENU */
    float gyro_bias_est[3];     /* [rad/s], FLU */
    float rates_filtered[3];    /* bias-corrected body rates used by the controller [rad/s] */
    float moment_cmd[3];        /* u2..u4 of eq. 6 [N m] before the mixer */
    float thrust_cmd;           /* u1 [N] before the mixer */
    uint32_t mixer_clipped;     /* ticks on which the mixer had to give something up */
    uint32_t rx_frames;         /* MAVLink frames accepted */
    uint32_t rx_bad_crc;        /* frames dropped for a bad CRC */
    uint32_t rx_dropped;        /* malformed frames dropped (refused headers, cut frames, signed without a key) */
    uint32_t setpoints_accepted;
    uint32_t setpoints_rejected; /* NaN/inf fields, non-unit quaternion, thrust outside [0, 1] */
    uint32_t tx_overflow;       /* outgoing bytes dropped because the tx buffer was full */
    uint32_t ticks;             /* 600 Hz ticks since init */
    uint32_t rx_bad_signature;  /* with a signing key: unsigned, badly signed or replayed frames refused */
    int32_t outside_fence;      /* 1: beyond the geofence (GF_*), setpoints ignored */
    uint32_t rx_resync;         /* bad frames whose bytes were parsed again from after their start byte */
    uint32_t rx_ignored;        /* well-formed frames not for this vehicle, of a type it does not handle, or of an unknown id */
} fw_status_t;

size_t fw_fleet_size(int n);
/* Initialise n vehicles; vehicle i is MAVLink system sysids[i], component 1. Returns 0 or -1. */
int fw_fleet_init(void *fleet, int n, const uint8_t *sysids);
/* One 600 Hz tick of every vehicle: estimator, failsafe, attitude controller, mixer, telemetry.
 * gyro, accel: (n, 3) row-major, body FLU, [rad/s] and specific force [m/s^2]
 * rotor_cmd:   (n, 4) out, commanded rotor speeds [rad/s] (0 when disarmed) */
void fw_fleet_step(void *fleet, int n, const float *gyro, const float *accel, float *rotor_cmd);
/* fw_fleet_step on the caller's float64 arrays (the loopback plant's): each input is rounded to
 * float once, as the float32 call's caller would, and each output widened exactly. */
void fw_fleet_step_f64(void *fleet, int n, const double *gyro, const double *accel, double *rotor_cmd);
/* The battery readings of vehicles 0..n-1 (their ADCs): terminal voltage [V] and current [A],
 * NaN for not measured (the default); taken by every tick until set again, reported in
 * SYS_STATUS with the charge they imply (core/battery.h). */
void fw_fleet_set_battery(void *fleet, int n, const float *volts, const float *amps);
/* One packet received by vehicle i's radio (a UDP datagram, one delivery of the loopback air),
 * parsed as a unit (MAVLink v2): a frame never spans two packets. Returns frames completed. */
int fw_rx(void *fleet, int i, const uint8_t *bytes, int len);
/* count packets in one call, in order, each as fw_rx(fleet, vehicle[k], ...) would take it: packet
 * k is bytes[end[k-1] .. end[k]) (end[-1] = 0). A packet for a vehicle index outside the fleet,
 * or of no bytes, is skipped. Returns the frames completed over all packets. */
int fw_fleet_rx(void *fleet, int count, const int32_t *vehicle, const int32_t *end, const uint8_t *bytes);
/* Bytes received by vehicle i over its wire (the UART of the bench), a byte stream: the only
 * path on which SETUP_SIGNING is taken. Returns frames completed. */
int fw_rx_wired(void *fleet, int i, const uint8_t *bytes, int len);
/* Take up to cap bytes vehicle i wants to send. Returns the number written to buf. */
int fw_tx(void *fleet, int i, uint8_t *buf, int cap);
/* fw_tx of vehicles 0..n-1 in one call: vehicle i's bytes go to buf[end[i-1] .. end[i]) (end[-1] =
 * 0), all it has queued while they fit in cap; what does not fit stays queued (cap >= n * 1024,
 * the firmware's queue, takes everything). Returns the bytes written, end[n-1]. */
int fw_fleet_tx(void *fleet, int n, uint8_t *buf, int cap, int32_t *end);
void fw_status(const void *fleet, int i, fw_status_t *out);
/* Re-initialise vehicle i (clears a latched termination), keeping its system id and its
 * signing key and timestamp (a reboot must not let a recorded frame be replayed). */
void fw_reset(void *fleet, int i);
/* MAVLink 2 signing for vehicle i: the 32-byte key and the timestamp to start from (10 us
 * since 2015-01-01); from then on it signs every frame and accepts only signed ones. */
void fw_set_signing_key(void *fleet, int i, const uint8_t *key, uint64_t timestamp);

#endif
