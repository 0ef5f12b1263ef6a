# microswarm firmware: host fleet library, C unit tests, Cortex-M3 images, benches.
#   make host    build/host/libmsfw.so (the loopback fleet, app/sim_api.h + app/core_api.h)
#   make airframe AIRFRAME=FILE.toml [AF_NAME=NAME]
#                build/airframe/NAME/libmsfw.so: the same library built from another airframe
#                file (NAME defaults to the file's stem); the builds above stay micro75's
#   make test    layer check, README check, C unit tests under ASan/UBSan
#   make cm3     Cortex-M3 product image (64 KiB flash / 20 KiB RAM) and the qemu bench image
#   make bench   build/host/bench_host (for callgrind, tools/bench/firmware_cost.py)
#   make layers  fails when a layer includes what it must not (README "Layers")
#   make fuzz    libFuzzer (clang) over the receive path for FUZZ_SECONDS (default 600);
#                make test runs fuzz-smoke: the same for FUZZ_SMOKE_SECONDS (30) from the seeds
#   make readme  regenerates README's parameter table from microswarm/onboard.toml
#                (make test runs readme-check: fails when it is stale)
# Everything generated goes to build/ (generated headers to build/gen/).

PYTHON ?= ../.venv/bin/python
MAVGEN ?= $(dir $(PYTHON))mavgen.py
B := build
G := $(B)/gen

CC ?= gcc
ARM := arm-none-eabi-
WARN := -std=c99 -Wall -Wextra -Werror -pedantic

# Include paths, one set per layer (README "Layers"). The core sees only itself and the
# generated headers; the adapter adds the generated MAVLink headers (-isystem: mavgen's
# headers use anonymous unions, rejected by -pedantic); the app sees everything it ties.
CORE_INC := -Icore -I$(G)
ADAPTER_INC := $(CORE_INC) -Iadapter -isystem $(B)/mavlink
APP_INC := $(ADAPTER_INC) -Iapp
CM3_INC := -Ihal/cm3 -I$(G)

CORE_SRC := $(wildcard core/*.c)
ADAPTER_SRC := $(wildcard adapter/*.c)
VEHICLE_SRC := $(CORE_SRC) $(ADAPTER_SRC) app/vehicle.c
HOST_SRC := app/host_fleet.c app/host_core_api.c
GEN := $(G)/airframe_gen.h $(G)/onboard_gen.h $(B)/mavlink/common/mavlink.h
HDRS := $(wildcard core/*.h adapter/*.h app/*.h) $(GEN)

.PHONY: all host airframe test cm3 bench gen layers readme readme-check fuzz fuzz-smoke fuzz-coverage clean
all: host test cm3 bench

gen: $(GEN)

$(G)/airframe_gen.h: ../microswarm/airframe.py ../microswarm/airframes/micro75.toml
	@mkdir -p $(G)
	$(PYTHON) -m microswarm.airframe $@

# rates, states and the parameter table (microswarm/onboard.toml)
$(G)/onboard_gen.h: ../microswarm/onboard.py ../microswarm/onboard.toml
	@mkdir -p $(G)
	$(PYTHON) -m microswarm.onboard header $@

# README's parameter table, between its onboard-params markers
readme:
	$(PYTHON) -m microswarm.onboard readme README.md

readme-check:
	$(PYTHON) -m microswarm.onboard readme README.md --check

$(B)/mavlink/common/mavlink.h:
	@mkdir -p $(B)/mavlink
	$(PYTHON) $(MAVGEN) --lang=C --wire-protocol=2.0 -o $(B)/mavlink \
	  "$$($(PYTHON) -c 'import pymavlink,os;print(os.path.dirname(pymavlink.__file__))')/dialects/v20/common.xml" >/dev/null

# ---- layers ----
layers: $(GEN)
	CC="$(CC)" ARM_CC="$(ARM)gcc" WARN="$(WARN)" B="$(B)" sh check_layers.sh

# ---- host ----
host: $(B)/host/libmsfw.so

$(B)/host/libmsfw.so: $(VEHICLE_SRC) $(HOST_SRC) $(HDRS)
	@mkdir -p $(B)/host
	$(CC) $(WARN) -O2 -fPIC -shared $(APP_INC) -o $@ $(VEHICLE_SRC) $(HOST_SRC) -lm

# ---- the host library of another airframe (tools/experiments/scaling.py) ----
# Its own airframe_gen.h in build/airframe/NAME/gen, found before build/gen's, with a copy of
# onboard_gen.h beside it (that header includes "airframe_gen.h", looked up first in its own
# folder); the MAVLink headers are shared. -Bsymbolic: the library calls its own functions
# even when another airframe's library is loaded in the same process.
AF_NAME ?= $(basename $(notdir $(AIRFRAME)))
AF_B := $(B)/airframe/$(AF_NAME)

ifeq ($(strip $(AIRFRAME)),)
airframe:
	@echo "make airframe needs AIRFRAME=path/to/airframe.toml" >&2; exit 2
else
airframe: $(AF_B)/libmsfw.so
endif

$(AF_B)/gen/airframe_gen.h: ../microswarm/airframe.py $(AIRFRAME)
	@mkdir -p $(@D)
	$(PYTHON) -m microswarm.airframe $@ $(AIRFRAME)

$(AF_B)/gen/onboard_gen.h: $(G)/onboard_gen.h
	@mkdir -p $(@D)
	cp $< $@

$(AF_B)/libmsfw.so: $(VEHICLE_SRC) $(HOST_SRC) $(filter-out $(G)/airframe_gen.h,$(HDRS)) $(AF_B)/gen/airframe_gen.h $(AF_B)/gen/onboard_gen.h
	$(CC) $(WARN) -O2 -fPIC -shared -Wl,-Bsymbolic -I$(AF_B)/gen $(APP_INC) -o $@ $(VEHICLE_SRC) $(HOST_SRC) -lm

# ---- benches (sources in bench/, not tests/) ----
BENCH_SRC := bench/bench_tick.c
BENCH_HDRS := bench/bench_tick.h

bench: $(B)/host/bench_host

$(B)/host/bench_host: $(VEHICLE_SRC) $(BENCH_SRC) bench/bench_host.c $(HDRS) $(BENCH_HDRS)
	@mkdir -p $(B)/host
	$(CC) $(WARN) -O2 -g $(APP_INC) -Ibench -o $@ $(VEHICLE_SRC) $(BENCH_SRC) bench/bench_host.c -lm

# ---- unit tests ----
SAN := -O1 -g -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer
TESTS := test_math test_mixer test_failsafe test_params test_mavlink test_keystore

test: layers readme-check fuzz-smoke $(addprefix $(B)/test/,$(TESTS))
	@set -e; for t in $(addprefix $(B)/test/,$(TESTS)); do echo "== $$t"; $$t; done

$(B)/test/%: tests/%.c tests/unit.h $(VEHICLE_SRC) app/keystore.c $(HDRS)
	@mkdir -p $(B)/test
	$(CC) $(WARN) $(SAN) $(APP_INC) -Itests -o $@ $< $(VEHICLE_SRC) app/keystore.c -lm

# ---- fuzzing (clang's libFuzzer, ASan, UBSan) ----
FUZZ_CC ?= clang
FUZZ_FLAGS := -std=c99 -Wall -Wextra -Werror -g -O1 -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all
FUZZ_SECONDS ?= 600
FUZZ_SMOKE_SECONDS ?= 30

$(B)/fuzz/fuzz_rx: fuzz/fuzz_rx.c $(VEHICLE_SRC) $(HDRS)
	@mkdir -p $(B)/fuzz/found
	$(FUZZ_CC) $(FUZZ_FLAGS) $(APP_INC) -o $@ fuzz/fuzz_rx.c $(VEHICLE_SRC) -lm

# new inputs go to build/fuzz/found; the committed seeds (fuzz/corpus, tools/fuzz_seeds.py) are read only
fuzz-smoke: $(B)/fuzz/fuzz_rx
	$< -max_total_time=$(FUZZ_SMOKE_SECONDS) -print_final_stats=1 -artifact_prefix=$(B)/fuzz/ $(B)/fuzz/found fuzz/corpus

fuzz: $(B)/fuzz/fuzz_rx
	$< -max_total_time=$(FUZZ_SECONDS) -print_final_stats=1 -artifact_prefix=$(B)/fuzz/ $(B)/fuzz/found fuzz/corpus

# region coverage of the receive path by the corpus found so far (llvm-cov, clang's)
fuzz-coverage: $(B)/fuzz/fuzz_rx
	@mkdir -p $(B)/fuzzcov
	$(FUZZ_CC) -std=c99 -g -O0 -fsanitize=fuzzer -fprofile-instr-generate -fcoverage-mapping $(APP_INC) \
	  -o $(B)/fuzzcov/fuzz_rx fuzz/fuzz_rx.c $(VEHICLE_SRC) -lm
	LLVM_PROFILE_FILE=$(B)/fuzzcov/rx.profraw $(B)/fuzzcov/fuzz_rx -runs=0 $(B)/fuzz/found fuzz/corpus >/dev/null 2>&1
	llvm-profdata merge -o $(B)/fuzzcov/rx.profdata $(B)/fuzzcov/rx.profraw
	llvm-cov report $(B)/fuzzcov/fuzz_rx -instr-profile=$(B)/fuzzcov/rx.profdata $(ADAPTER_SRC) app/vehicle.c

# ---- Cortex-M3 ----
ARM_FLAGS := -mcpu=cortex-m3 -mthumb -Os -ffunction-sections -fdata-sections $(WARN) $(APP_INC) $(CM3_INC)
CM3_HAL := $(filter-out hal/cm3/startup.c,$(wildcard hal/cm3/*.c))
CM3_HDRS := $(wildcard hal/cm3/*.h)

cm3: $(B)/cm3/msfw.elf $(B)/cm3/bench.elf
	$(ARM)size $^

$(B)/cm3/msfw.elf: $(VEHICLE_SRC) hal/cm3/startup.c $(CM3_HAL) app/cm3_main.c app/keystore.c hal/cm3/product.ld $(HDRS) $(CM3_HDRS)
	@mkdir -p $(B)/cm3
	$(ARM)gcc $(ARM_FLAGS) -nostartfiles --specs=nano.specs --specs=nosys.specs -Wl,--gc-sections \
	  -T hal/cm3/product.ld -Wl,-Map=$(B)/cm3/msfw.map -o $@ $(VEHICLE_SRC) hal/cm3/startup.c $(CM3_HAL) app/cm3_main.c app/keystore.c -lm

$(B)/cm3/bench.elf: $(VEHICLE_SRC) hal/cm3/startup.c bench/cm3_bench_main.c $(BENCH_SRC) hal/cm3/bench.ld $(HDRS) $(CM3_HDRS) $(BENCH_HDRS)
	@mkdir -p $(B)/cm3
	$(ARM)gcc $(ARM_FLAGS) -Ibench -DCM3_SEMIHOSTING --specs=rdimon.specs -Wl,--gc-sections \
	  -T hal/cm3/bench.ld -o $@ $(VEHICLE_SRC) hal/cm3/startup.c bench/cm3_bench_main.c $(BENCH_SRC) -lm

clean:
	rm -rf $(B)
