"""CPU affinity and scheduling of the daemon's processes (``[daemon] cpus``, ``realtime``, ``nice``).

Real-time scheduling (``SCHED_RR``) needs CAP_SYS_NICE or an rtprio limit; where it
is refused, the nice value is applied instead and the report says so.  Round-robin, not
FIFO: the processes of the control path share one priority, and under FIFO one stuck in a
loop would hold its CPU from the others for good (the real-time throttle's share goes to the
normal processes, not to them), so the supervisor could never end the flight; under RR it
gets the CPU back every quantum (100 ms).  A healthy tick blocks long before a quantum ends,
so the two run alike.  What was
applied is returned as plain data for the flight's manifest.

The real-time processes are the control path: the supervisor (the mocap ingest, the pose
bus, commands, the emergency stop), its libmotioncapture client and the workers, at one
priority (the supervisor hands a worker the CPU when the poses are on the bus; measured:
the supervisor above the workers made it finish its housekeeping first, 250 vehicles'
pose-to-link p50 1.6 -> 2.2 ms).  Any other child process starts on the normal scheduling
again (``SCHED_RESET_ON_FORK``): the dashboard, the ground-station router and the Foxglove
feed never run at real-time priority, so no flood on one of their doors takes a CPU from
the control loop.  ``fly --sim``'s simulator, the stand-in for the mocap system and the
vehicles, asks for a priority of its own below the daemon's.
"""
from __future__ import annotations

import ctypes
import gc
import os
import signal

# low among real-time priorities: above every normal process, below the kernel's threads
REALTIME_PRIORITY = 10       # the control path: the supervisor, its mocap client, the workers
SIM_PRIORITY = 8             # fly --sim's simulator process (the vehicles' stand-in); its mocap thread one above
REALTIME_POLICY = getattr(os, "SCHED_RR", 2)   # round-robin at one priority (module docstring)
_RESET_ON_FORK = getattr(os, "SCHED_RESET_ON_FORK", 0)
_POLICY_NAMES = {getattr(os, "SCHED_RR", 2): "SCHED_RR", getattr(os, "SCHED_FIFO", 1): "SCHED_FIFO"}


def policy_name(policy: int) -> str:
    """``"SCHED_RR"``, ``"SCHED_FIFO"`` or ``"SCHED_OTHER"`` of a policy number."""
    return _POLICY_NAMES.get(policy & ~_RESET_ON_FORK, "SCHED_OTHER")


def apply(cpus=(), realtime: bool = False, nice: int = 0, priority: int = REALTIME_PRIORITY) -> dict:
    """Pin this process to ``cpus`` (empty: leave the mask), ask for SCHED_RR at ``priority``
    if ``realtime`` (its children start on the normal scheduling: module docstring), else (or
    if refused) add ``nice``.  Never raises for a refusal; returns what holds now."""
    out: dict = {}
    if cpus:
        try:
            os.sched_setaffinity(0, set(int(c) for c in cpus))
        except (OSError, ValueError) as exc:
            out["cpus_error"] = str(exc)
    try:
        out["cpus"] = sorted(os.sched_getaffinity(0))
    except AttributeError:
        out["cpus"] = None
    policy = "SCHED_OTHER"
    if realtime:
        try:
            os.sched_setscheduler(0, REALTIME_POLICY | _RESET_ON_FORK, os.sched_param(priority))
            policy = f"{policy_name(REALTIME_POLICY)} {priority}"
        except (OSError, AttributeError) as exc:
            out["realtime_error"] = f"{policy_name(REALTIME_POLICY)} refused ({exc}); nice {nice} instead"
    if policy == "SCHED_OTHER" and nice:
        try:
            os.nice(int(nice))
        except OSError as exc:        # a negative nice value needs privileges
            out["nice_error"] = str(exc)
    out["policy"] = policy
    out["nice"] = os.nice(0)
    return out


def share_realtime(pid: int) -> None:
    """Give process ``pid`` (a child on the control path: the mocap client) this process's
    real-time policy and priority, if this process has one (a child of ours may be given what
    we hold; should the system refuse, the child stays on the normal scheduling)."""
    try:
        if os.sched_getscheduler(0) & ~_RESET_ON_FORK == REALTIME_POLICY:
            os.sched_setscheduler(pid, REALTIME_POLICY | _RESET_ON_FORK, os.sched_getparam(0))
    except (OSError, AttributeError):
        pass


def name_process(name: str) -> None:
    """The name ps, top and /proc/PID/comm show for this process (Linux keeps 15 bytes)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(15, name.encode()[:15], 0, 0, 0)   # PR_SET_NAME
    except (OSError, AttributeError):
        pass


def die_with_parent() -> int:
    """Ask Linux to SIGTERM this process when the supervisor dies (even by SIGKILL); returns
    the supervisor's pid so the loop can also notice a change of parent."""
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)          # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    return parent


PROFILE_ENV = "MICROSWARM_PROFILE_DIR"   # set: each process of the daemon writes a cProfile of its run there


def run_profiled(name: str, fn, *args):
    """``fn(*args)``; with ``$MICROSWARM_PROFILE_DIR`` set, under cProfile into ``<name>.prof``
    there (the supervisor, each worker and the simulator: where the time goes, for tools/bench/)."""
    where = os.environ.get(PROFILE_ENV)
    if not where:
        return fn(*args)
    import cProfile
    prof = cProfile.Profile()
    try:
        return prof.runcall(fn, *args)
    finally:
        prof.dump_stats(os.path.join(where, f"{name}.prof"))


class CollectorAtSafePoints:
    """Python's cyclic garbage collector, run where the loop says instead of at whatever
    allocation crosses a threshold: a collection at a threshold fell on the pose-to-setpoint
    path, and a full one took 43 ms in a 250-vehicle worker (one in a 14 s flight: a 43 ms
    setpoint gap).  On start the objects built so far (the node, its tables) are frozen out of
    every later collection (``gc.freeze``), and automatic collection is off; :meth:`collect`,
    called where a pause costs nothing (after a tick's setpoints are out), runs the collection
    the thresholds would have run by now, of the same generation, or nothing.  ``stop`` puts
    automatic collection back."""

    def __init__(self) -> None:
        gc.collect()
        gc.freeze()
        self._thresholds = gc.get_threshold()
        self._was_enabled = gc.isenabled()
        gc.disable()

    def collect(self) -> int | None:
        """The generation collected now (None: none was due), as CPython's thresholds decide:
        once more than threshold0 objects were allocated, the oldest generation whose count is
        over its threshold (1: collections of 0 since one of 1; 2: of 1 since one of 2), else 0."""
        (c0, c1, c2), (t0, t1, t2) = gc.get_count(), self._thresholds
        if c0 <= t0:
            return None
        generation = 2 if c2 > t2 else 1 if c1 > t1 else 0
        gc.collect(generation)
        return generation

    def stop(self) -> None:
        if self._was_enabled:
            gc.enable()
