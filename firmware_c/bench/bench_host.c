/* Host bench: bench_host [N] runs N ticks; run under callgrind with
 * --toggle-collect=bench_tick to count instructions per tick. */
#include "bench_tick.h"
#include <stdio.h>
#include <stdlib.h>

int main(int argc, char **argv)
{
    static bench_t b;
    long i, n = argc > 1 ? atol(argv[1]) : 6000;
    bench_init(&b);
    for (i = 0; i < n; i++) {
        bench_tick(&b);
    }
    printf("ticks %ld state %d rotor_sum %.1f\n", n, (int)b.v.fs.state, (double)b.rotor_sum);
    return 0;
}
