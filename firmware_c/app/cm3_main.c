/*
 * Cortex-M3 product app: the one vehicle instance, a 600 Hz SysTick loop, UART MAVLink
 * link. The ISR only raises a flag; all work runs in the main loop, one tick per flag.
 * This is where the HAL's plain arrays become the core's types.
 */
#include <stdint.h>
#include "vehicle.h"
#include "fw_config.h"
#include "imu.h"
#include "motors.h"
#include "systick.h"
#include "uart.h"

static volatile uint32_t tick_pending;   /* set by SysTick, cleared by the loop */
static vehicle_t vehicle;                /* the app owns the one instance */

void SysTick_Handler(void)
{
    tick_pending++;
}

int main(void)
{
    uint8_t buf[64];
    static uint8_t txq[128];
    int tx_len = 0, tx_off = 0;
    float gyro[3], accel[3];
    vehicle_in_t in;
    vehicle_out_t out;

    vehicle_init(&vehicle, 1);            /* system id: from board config when it exists */
    uart_init(57600u);
    systick_init(FW_RATE_HZ);
    for (;;) {
        int n = uart_read(buf, (int)sizeof buf);
        if (n > 0) {
            vehicle_rx(&vehicle, buf, n);      /* the radio's UART: no key is taken here (a bench wire would use vehicle_rx_wired) */
        }
        if (tx_off == tx_len) {
            tx_len = vehicle_tx(&vehicle, txq, (int)sizeof txq);
            tx_off = 0;
        }
        tx_off += uart_write(txq + tx_off, tx_len - tx_off);
        if (tick_pending) {
            tick_pending = 0;
            imu_read(gyro, accel);
            in.gyro = v3(gyro[0], gyro[1], gyro[2]);
            in.accel = v3(accel[0], accel[1], accel[2]);
            vehicle_step(&vehicle, &in, &out);
            motors_write(out.rotor_speed);
        }
    }
}
