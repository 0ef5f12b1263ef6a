#!/bin/sh
# Layer check of the firmware (README "Layers"); run by `make layers` (part of `make test`).
# Exits 1 with one line per violation when a layer includes what it must not:
#  1. every core/*.c compiles with only -Icore -I$B/gen (no MAVLink, no app, no hal path);
#     every hal/cm3/*.c with only -Ihal/cm3 -I$B/gen (arm-none-eabi-gcc);
#  2. the dependency list of every file (gcc -MM with every include path offered, so a
#     forbidden include is found and named rather than just missing) stays inside the
#     folders its layer may use;
#  3. only adapter/ writes an #include of a MAVLink header;
#  4. only adapter/ includes its inside, adapter/mav_protocols.h.
# Environment: CC, ARM_CC, WARN, B (the Makefile passes them).
set -u
B=${B:-build}
G=$B/gen
CC=${CC:-gcc}
ARM_CC=${ARM_CC:-arm-none-eabi-gcc}
WARN=${WARN:--std=c99 -Wall -Wextra -Werror -pedantic}
ALL_INC="-Icore -Iadapter -Iapp -Ihal/cm3 -Ibench -I$G -I$B/mavlink"
bad=0
fail() { echo "layers: $*" >&2; bad=1; }

# 1. compile with the layer's own include paths only
for f in core/*.c; do
    $CC $WARN -fsyntax-only -Icore -I$G "$f" || fail "$f does not compile with only -Icore -I$G"
done
for f in hal/cm3/*.c; do
    $ARM_CC -mcpu=cortex-m3 -mthumb $WARN -fsyntax-only -Ihal/cm3 -I$G "$f" \
        || fail "$f does not compile with only -Ihal/cm3 -I$G"
done

# 2. dependency lists: deps FILE ALLOWED-PATTERN... (shell patterns on the paths gcc prints)
deps() {
    f=$1; shift
    list=$($CC -MM -MT x -x c $ALL_INC "$f" 2>/dev/null | sed -e 's/^x://' -e 's/\\$//' | tr ' ' '\n' | sed '/^$/d')
    [ -n "$list" ] || { fail "$f: gcc -MM failed (an include that exists nowhere?)"; return; }
    first= n=0
    for d in $list; do
        [ "$d" = "$f" ] && continue
        ok=0
        for pat in "$@"; do
            case $d in $pat) ok=1 ;; esac
        done
        if [ $ok = 0 ]; then
            n=$((n + 1))
            [ -n "$first" ] || first=$d
        fi
    done
    [ $n = 0 ] || fail "$f includes $first$( [ $n -gt 1 ] && echo " and $((n - 1)) more headers outside its layer") (allowed: $*)"
}
GENH="$G/airframe_gen.h $G/onboard_gen.h"
for f in core/*.[ch]; do
    deps "$f" 'core/*' "$G/airframe_gen.h" "$G/onboard_gen.h"
done
for f in adapter/*.[ch]; do
    deps "$f" 'core/*' 'adapter/*' "$G/*" "$B/mavlink/*"
done
for f in hal/cm3/*.[ch]; do
    deps "$f" 'hal/cm3/*' "$G/airframe_gen.h" "$G/onboard_gen.h"
done
for f in app/*.[ch]; do
    case $f in
        app/cm3_*) deps "$f" 'core/*' 'adapter/*' 'app/*' 'hal/cm3/*' "$G/*" "$B/mavlink/*" ;;
        *) deps "$f" 'core/*' 'adapter/*' 'app/*' "$G/*" "$B/mavlink/*" ;;
    esac
done
for f in bench/*.[ch]; do
    case $f in
        bench/cm3_*) deps "$f" 'core/*' 'adapter/*' 'app/*' 'bench/*' 'hal/cm3/*' "$G/*" "$B/mavlink/*" ;;
        *) deps "$f" 'core/*' 'adapter/*' 'app/*' 'bench/*' "$G/*" "$B/mavlink/*" ;;
    esac
done

# 3. a MAVLink header written in an #include outside adapter/ (tests/ are the GCS: free)
hits=$(grep -nE '^[[:space:]]*#[[:space:]]*include[[:space:]]*[<"](common/|mavlink|minimal/|standard/)' \
       core/* app/* hal/*/* bench/* 2>/dev/null)
[ -z "$hits" ] || fail "MAVLink headers are included only in adapter/:
$hits"

# 4. the adapter's inside (one sub-protocol per file) stays behind mav_adapter.h
hits=$(grep -nE '^[[:space:]]*#[[:space:]]*include[[:space:]]*"mav_protocols.h"' core/* app/* hal/*/* bench/* 2>/dev/null)
[ -z "$hits" ] || fail "adapter/mav_protocols.h is included only in adapter/ (others use mav_adapter.h):
$hits"

[ $bad = 0 ] && echo "layers: ok (core, adapter, app, hal/cm3, bench)"
exit $bad
