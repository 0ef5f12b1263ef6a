/*
 * IMU HAL. The paper's board has a 3-axis accelerometer, a 2-axis 2000 deg/s and a
 * 1-axis 500 deg/s gyro (3.2); their bus drivers are not written yet: imu_read returns
 * the at-rest reading so that the loop runs. Plain float arrays, body FLU, SI units: the
 * HAL knows no core types (the app converts).
 */
#ifndef IMU_H
#define IMU_H

/* gyro [rad/s] and specific force [m/s^2], body FLU */
void imu_read(float gyro[3], float accel[3]);

#endif
