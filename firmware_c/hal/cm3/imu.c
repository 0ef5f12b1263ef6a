#include "imu.h"
#include "airframe_gen.h"

void imu_read(float gyro[3], float accel[3])
{
    int i;
    for (i = 0; i < 3; i++) {
        gyro[i] = 0.0f;
        accel[i] = 0.0f;
    }
    accel[2] = AIRFRAME_GRAVITY;   /* at rest: +g along b3 */
}
