/*
 * Motor HAL: one speed command per rotor to the motor controller board at 600 Hz (paper
 * 3.3); motors_write is where that bus write goes (not written yet).
 */
#ifndef MOTORS_H
#define MOTORS_H

/* rotor_speed [rad/s], rotors 1..4 (docs/conventions.md) */
void motors_write(const float rotor_speed[4]);

#endif
