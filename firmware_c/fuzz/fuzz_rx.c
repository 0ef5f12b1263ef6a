/* libFuzzer harness of the vehicle's receive path (adapter/ through app/vehicle.c).
 *
 * The input is split into radio packets: each packet is a length byte L then up to L bytes
 * (the radio and UDP deliver units, parsed by vehicle_rx_packet); the last byte of the input
 * also selects whether the whole input is fed once more as a UART byte stream (vehicle_rx).
 * Between packets the vehicle runs a 600 Hz tick at rest and its telemetry is drained, so
 * replies, parameter streams and the failsafe state machine run on what was received.
 * Built with -fsanitize=fuzzer,address,undefined: any out-of-bounds access, overflow or
 * undefined behaviour is a crash.  Seeds: fuzz/corpus/ (tools/fuzz_seeds.py). */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "vehicle.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static vehicle_t v;
    vehicle_in_t in;
    vehicle_out_t out;
    uint8_t tx[512];
    size_t i = 0;

    vehicle_init(&v, 1);
    memset(&in, 0, sizeof in);
    in.accel.z = 9.81f;                               /* at rest, level */
    while (i < size) {
        size_t len = data[i++];
        if (len > size - i) {
            len = size - i;
        }
        vehicle_rx_packet(&v, data + i, (int)len);
        i += len;
        vehicle_step(&v, &in, &out);
        while (vehicle_tx(&v, tx, (int)sizeof tx) > 0) {
        }
    }
    if (size > 0 && (data[size - 1] & 1u)) {
        vehicle_rx(&v, data, (int)size);              /* the same bytes as a UART stream */
        vehicle_step(&v, &in, &out);
    }
    return 0;
}
