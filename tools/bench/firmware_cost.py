"""Cost of one 600 Hz firmware tick (one SET_ATTITUDE_TARGET parsed, estimator,
failsafe, attitude controller eq. 6, mixer, telemetry), and the Cortex-M3 footprint.

    .venv/bin/python tools/bench/firmware_cost.py [--ticks N]

Builds firmware_c's bench and cm3 targets (sources in firmware_c/bench/: bench_tick.c is
the tick, bench_host.c the callgrind driver, cm3_bench_main.c the qemu one), then prints:
- host instructions per tick, from callgrind (--toggle-collect=bench_tick);
- cm3 flash and RAM of the product image (arm-none-eabi-size) against 64 / 20 KiB;
- cm3 instructions per tick under qemu -icount shift=0 against the 120,000-cycle budget
  (72 MHz / 600 Hz; instructions are a lower bound on cycles);
and one JSON line with the same figures.
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from microswarm.onboard import ONBOARD

FW = Path(__file__).resolve().parents[2] / "firmware_c"
BUDGET_CYCLES = 72_000_000 // ONBOARD.tick_hz   # 72 MHz Cortex-M3 (paper 3.2), one tick
FLASH_KIB, RAM_KIB, STACK = 64, 20, 4096


def run(cmd, **kw):
    return subprocess.run(cmd, check=True, capture_output=True, text=True, **kw)


def host_instructions(ticks: int) -> float:
    exe = FW / "build" / "host" / "bench_host"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cg.out"
        res = run(["valgrind", "--tool=callgrind", "--toggle-collect=bench_tick",
                   f"--callgrind-out-file={out}", str(exe), str(ticks)])
    m = re.search(r"Collected\s*:\s*(\d+)", res.stderr)
    return int(m.group(1)) / ticks


def cm3_size() -> dict:
    res = run(["arm-none-eabi-size", "-A", str(FW / "build" / "cm3" / "msfw.elf")])
    sec = {m.group(1): int(m.group(2)) for m in re.finditer(r"^(\.\S+)\s+(\d+)", res.stdout, re.M)}
    flash = sum(sec.get(s, 0) for s in (".isr_vector", ".text", ".ARM.exidx", ".data"))
    ram_static = sec.get(".data", 0) + sec.get(".bss", 0)
    return {"flash_bytes": flash, "ram_static_bytes": ram_static, "ram_stack_bytes": sec.get(".stack", STACK)}


def cm3_instructions() -> float:
    res = run(["qemu-system-arm", "-M", "lm3s6965evb", "-nographic", "-semihosting",
               "-icount", "shift=0", "-kernel", str(FW / "build" / "cm3" / "bench.elf")], timeout=120)
    return float(re.search(r"CM3_INSTR_PER_TICK\s+(\d+)", res.stdout).group(1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=6000, help="host ticks under callgrind")
    args = ap.parse_args(argv)
    run(["make", "-C", str(FW), "bench", "cm3"])
    host = host_instructions(args.ticks)
    size = cm3_size()
    cm3 = cm3_instructions()
    ram = size["ram_static_bytes"] + size["ram_stack_bytes"]
    print(f"host (x86-64 -O2) instructions per tick: {host:,.0f}")
    print(f"cm3 flash: {size['flash_bytes']:,} B of {FLASH_KIB} KiB "
          f"({100 * size['flash_bytes'] / (FLASH_KIB * 1024):.0f} %)")
    print(f"cm3 RAM: {size['ram_static_bytes']:,} B data+bss + {size['ram_stack_bytes']:,} B stack "
          f"= {ram:,} B of {RAM_KIB} KiB ({100 * ram / (RAM_KIB * 1024):.0f} %)")
    print(f"cm3 (qemu, -Os, soft float) instructions per tick: {cm3:,.0f} of a {BUDGET_CYCLES:,}-cycle "
          f"budget ({100 * cm3 / BUDGET_CYCLES:.0f} %)")
    print(json.dumps({"host_instr_per_tick": round(host), "cm3_instr_per_tick": round(cm3),
                      "cm3_budget_cycles": BUDGET_CYCLES, "cm3_flash_bytes": size["flash_bytes"],
                      "cm3_ram_bytes": ram, "flash_limit_bytes": FLASH_KIB * 1024,
                      "ram_limit_bytes": RAM_KIB * 1024}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
