#include "motors.h"

void motors_write(const float rotor_speed[4])
{
    (void)rotor_speed;
}
