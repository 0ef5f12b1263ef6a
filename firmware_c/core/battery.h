/*
 * The pack's state of charge from its terminal voltage and current, for SYS_STATUS.
 *
 * The airframe's open-circuit curve of one Li-Po cell (Chen and Rincon-Mora 2006, eq. 7:
 * V_oc(s) = c0 exp(-c1 s) + c2 + c3 s + c4 s^2 + c5 s^3, airframe battery_ocv, rising in
 * s) inverted at V_oc = V / cells + R_cell I: the sag of the cells' internal resistance
 * under the current I added back, so that the estimate does not drop with every climb.
 * The same model the loopback plant discharges (docs/physics.md, "Battery sag").
 */
#ifndef BATTERY_H
#define BATTERY_H

/* Percent remaining, 0..100, of a pack at terminal voltage volts [V] delivering amps [A]
 * (a current not measured: pass 0); -1 when volts is not a positive finite number. */
int battery_remaining_percent(float volts, float amps);

#endif
