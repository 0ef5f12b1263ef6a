# microswarm: set-up, demo and tests (DESIGN.md "Set-up, demo, tests"). All targets are idempotent.
PYTHON_SYS ?= python3
VENV       := .venv
PY         := $(VENV)/bin/python
STAMP      := $(VENV)/.microswarm-installed
# Debian packages the build and the benchmarks need: the Cortex-M3 cross toolchain with
# newlib, qemu for the M3 image, valgrind for instruction counts, clang for libFuzzer, iproute2
# for the network-namespace hosts of the multi-host tests.
DEB_TOOLS  := arm-none-eabi-gcc:gcc-arm-none-eabi arm-none-eabi-size:binutils-arm-none-eabi \
              qemu-system-arm:qemu-system-arm valgrind:valgrind clang:clang ip:iproute2
DEB_FILES  := /usr/lib/arm-none-eabi/newlib/libc.a:libnewlib-arm-none-eabi

.PHONY: setup demo test test-c test-py imports deb-packages firmware codec clean experiments

setup: deb-packages $(STAMP) firmware codec

$(VENV)/bin/python:
	$(PYTHON_SYS) -c 'import sys; assert sys.version_info >= (3, 11), "microswarm needs Python >= 3.11"'
	$(PYTHON_SYS) -m venv $(VENV)

$(STAMP): pyproject.toml | $(VENV)/bin/python
	$(PY) -m pip install --quiet --upgrade pip
	@# -qq: setuptools' editable build prints an information note ("be careful with folders ... same
	@# name as your package") as a warning on every install; errors still show
	$(PY) -m pip install -qq -e '.[test]'
	touch $@

deb-packages:
	@missing=""; \
	for pair in $(DEB_TOOLS); do command -v $${pair%%:*} >/dev/null 2>&1 || missing="$$missing $${pair##*:}"; done; \
	for pair in $(DEB_FILES); do [ -e $${pair%%:*} ] || missing="$$missing $${pair##*:}"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

firmware: $(STAMP)
	$(MAKE) -C firmware_c PYTHON=../$(PY) host

# the bridge's batched MAVLink codec (bridge/mavlink/codec/batch_codec.h); it includes the headers
# mavgen generates for the firmware, hence after firmware (order-only: a no-op once built)
CODEC_LIB := bridge/mavlink/codec/build/libmscodec.so
CODEC_SRC := bridge/mavlink/codec/batch_codec.c bridge/mavlink/codec/batch_codec.h bridge/mavlink/codec/rx_book.c bridge/mavlink/codec/rx_book.h
MAVLINK_H := firmware_c/build/mavlink/common/mavlink.h

# the links' batched UDP calls (bridge/links/batch_io/udp_batch.h): a tick's datagrams in one call
IO_LIB := bridge/links/batch_io/build/libmsio.so
IO_SRC := bridge/links/batch_io/udp_batch.c bridge/links/batch_io/udp_batch.h

# the group node's position controller compiled (bridge/control/compiled/position.h): eq. 5 in one call;
# its references sampled in one call (reference.h); a tick's poses taken from the pose bus in one call (intake.h)
CONTROL_LIB := bridge/control/compiled/build/libmscontrol.so
CONTROL_SRC := bridge/control/compiled/position.c bridge/control/compiled/position.h \
               bridge/control/compiled/reference.c bridge/control/compiled/reference.h \
               bridge/control/compiled/intake.c bridge/control/compiled/intake.h

# the supervision's quiet check compiled (bridge/supervision/compiled/quiet.h): a steady hover's tick in one call
SUPERVISION_LIB := bridge/supervision/compiled/build/libmssupervision.so
SUPERVISION_SRC := bridge/supervision/compiled/quiet.c bridge/supervision/compiled/quiet.h

# the mocap node's per-frame arithmetic compiled (mocap/compiled/filters.h): the filters in one call each
MOCAP_LIB := mocap/compiled/build/libmsmocap.so
MOCAP_SRC := mocap/compiled/filters.c mocap/compiled/filters.h

codec: $(CODEC_LIB) $(IO_LIB) $(CONTROL_LIB) $(SUPERVISION_LIB) $(MOCAP_LIB)

$(IO_LIB): $(IO_SRC)
	@mkdir -p $(@D)
	$(CC) -std=c99 -Wall -Wextra -Werror -pedantic -O2 -fPIC -shared -o $@ bridge/links/batch_io/udp_batch.c

$(CONTROL_LIB): $(CONTROL_SRC)
	@mkdir -p $(@D)
	$(CC) -std=c99 -Wall -Wextra -Werror -pedantic -O2 -fPIC -shared -o $@ bridge/control/compiled/position.c \
	  bridge/control/compiled/reference.c bridge/control/compiled/intake.c -lm

$(SUPERVISION_LIB): $(SUPERVISION_SRC)
	@mkdir -p $(@D)
	$(CC) -std=c99 -Wall -Wextra -Werror -pedantic -O2 -fPIC -shared -o $@ bridge/supervision/compiled/quiet.c

$(MOCAP_LIB): $(MOCAP_SRC)
	@mkdir -p $(@D)
	$(CC) -std=c99 -Wall -Wextra -Werror -pedantic -O2 -fPIC -shared -o $@ mocap/compiled/filters.c -lm

$(CODEC_LIB): $(CODEC_SRC) $(wildcard $(MAVLINK_H)) | firmware
	@mkdir -p $(@D)
	$(CC) -std=c99 -Wall -Wextra -Werror -pedantic -O2 -fPIC -shared \
	  -isystem firmware_c/build/mavlink -o $@ bridge/mavlink/codec/batch_codec.c bridge/mavlink/codec/rx_book.c -lm

demo: setup
	$(VENV)/bin/microswarm fly --sim 4 --scenario hover --duration 10

test-c: setup
	$(MAKE) -C firmware_c PYTHON=../$(PY) test cm3

test-py: setup
	$(PY) -m pytest

# the import contracts of pyproject.toml ([tool.importlinter]), with import-linter
imports: setup
	$(PY) tools/check_imports.py

test: imports test-c test-py

# every experiment of the paper in loopback (tools/experiments/run_all.py): figures, tables and
# build/experiments/index.md; EXPERIMENTS_FLAGS=--quick for a short smoke run
experiments: setup
	$(PY) tools/experiments/run_all.py --out build/experiments $(EXPERIMENTS_FLAGS)

clean:
	$(MAKE) -C firmware_c clean
	rm -rf bridge/mavlink/codec/build bridge/links/batch_io/build bridge/control/compiled/build \
	  bridge/supervision/compiled/build mocap/compiled/build
