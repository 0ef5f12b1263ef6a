/*
 * Cortex-M3 product app: the one vehicle instance, a 600 Hz SysTick loop, the radio on
 * UART0 and the bench wire on UART1 (the only path that installs a signing key), and the
 * signing key and clock kept in flash across reboots (keystore.h). The ISR only raises a
 * flag; all work runs in the main loop, one tick per flag. This is where the HAL's plain
 * arrays become the core's types.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#include "vehicle.h"
#include "keystore.h"
#include "fw_config.h"
#include "flash.h"
#include "imu.h"
#include "motors.h"
#include "systick.h"
#include "uart.h"

extern uint32_t _keystore;               /* product.ld: three pages at the top of flash */
static volatile uint32_t tick_pending;   /* set by SysTick, cleared by the loop */
static vehicle_t vehicle;                /* the app owns the one instance */

typedef struct {
    uint8_t buf[128];
    int len, off;
} txq_t;

void SysTick_Handler(void)
{
    tick_pending++;
}

static keystore_t flash_keystore(void)
{
    keystore_t ks;
    uint32_t base = (uint32_t)(uintptr_t)&_keystore;
    ks.erase = flash_erase;
    ks.program = flash_program;
    ks.read = flash_read;
    ks.key_page = base;
    ks.log_page[0] = base + FLASH_PAGE_BYTES;
    ks.log_page[1] = base + 2u * FLASH_PAGE_BYTES;
    ks.page_bytes = FLASH_PAGE_BYTES;
    return ks;
}

/* the wire shares the vehicle's replies with the radio: both see every frame sent */
static void pump(uart_port_t port, txq_t *q, const uint8_t *fresh, int n)
{
    if (q->off == q->len && n > 0) {
        memcpy(q->buf, fresh, (size_t)n);
        q->len = n;
        q->off = 0;
    }
    q->off += uart_write(port, q->buf + q->off, q->len - q->off);
}

int main(void)
{
    static txq_t radio_q, wire_q;
    uint8_t buf[64], key[32], saved_key[32], out_buf[128];
    uint64_t ts, saved_ts = 0;
    int signing, n;
    float gyro[3], accel[3];
    vehicle_in_t in;
    vehicle_out_t out;
    keystore_t ks = flash_keystore();

    vehicle_init(&vehicle, 1);            /* system id: from board config when it exists */
    flash_init();
    memset(saved_key, 0, sizeof saved_key);
    if (keystore_load(&ks, key, &ts)) {   /* signing survives the reboot, its clock ahead */
        vehicle_set_signing_key(&vehicle, key, ts);
        memcpy(saved_key, key, 32);
        keystore_save_timestamp(&ks, ts);
        saved_ts = ts;
    }
    uart_init(UART_RADIO, 57600u);
    uart_init(UART_WIRE, 115200u);
    systick_init(FW_RATE_HZ);
    for (;;) {
        n = uart_read(UART_RADIO, buf, (int)sizeof buf);
        if (n > 0) {
            vehicle_rx(&vehicle, buf, n);          /* the radio: a key is never taken here */
        }
        n = uart_read(UART_WIRE, buf, (int)sizeof buf);
        if (n > 0) {
            vehicle_rx_wired(&vehicle, buf, n);    /* the bench: SETUP_SIGNING */
            signing = vehicle_signing(&vehicle, key, &ts);
            if (!signing) {
                memset(key, 0, sizeof key);
            }
            if (memcmp(key, saved_key, 32) != 0) {   /* installed, replaced or removed */
                keystore_save_key(&ks, key, ts);
                memcpy(saved_key, key, 32);
                saved_ts = ts;
            }
        }
        n = (radio_q.off == radio_q.len && wire_q.off == wire_q.len)
            ? vehicle_tx(&vehicle, out_buf, (int)sizeof out_buf) : 0;
        pump(UART_RADIO, &radio_q, out_buf, n);
        pump(UART_WIRE, &wire_q, out_buf, n);
        if (tick_pending) {
            tick_pending = 0;
            imu_read(gyro, accel);
            in.gyro = v3(gyro[0], gyro[1], gyro[2]);
            in.accel = v3(accel[0], accel[1], accel[2]);
            in.battery_v = NAN;           /* no battery ADC on this board yet: SYS_STATUS says unknown */
            in.battery_a = NAN;
            vehicle_step(&vehicle, &in, &out);
            motors_write(out.rotor_speed);
            if (vehicle_signing(&vehicle, key, &ts) && ts - saved_ts >= KS_SAVE_PERIOD) {
                keystore_save_timestamp(&ks, ts);    /* once a minute of the signing clock */
                saved_ts = ts;
            }
        }
    }
}
