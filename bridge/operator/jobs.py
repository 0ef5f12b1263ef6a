"""Requests prepared off the control loop: one worker thread, each job answered in a later poll.

Reading a plan file and checking its trajectories, or parsing and checking a long inline
trajectory, takes tens of milliseconds (a 16-vehicle plan: 27 to 53 ms here), several ticks.
In real time the dispatcher (``bridge/operator/dispatch.py``) prepares such a request here
against a snapshot of the flight and finishes it in a later poll; a job not ready within
JOB_DEADLINE is refused.
"""
from __future__ import annotations

import concurrent.futures
import time
from typing import Callable

JOB_DEADLINE = 10.0          # [s] a request prepared off the loop that is not ready by then is refused


class Job:
    """A request being prepared on the queue's thread; ``finish(reply)`` answers it."""
    __slots__ = ("future", "started", "finish", "peer", "obj")

    def __init__(self, future: concurrent.futures.Future, finish: Callable[[dict], None], peer: str, obj):
        self.future, self.finish, self.peer, self.obj = future, finish, peer, obj
        self.started = time.monotonic()


class JobQueue:
    """Jobs run one at a time on a thread of their own, in the order started."""

    def __init__(self):
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="ms-commands")
        self._jobs: list[Job] = []
        self.done = 0                # jobs answered (ready, refused or out of time)

    def start(self, fn, *args, finish: Callable[[dict], None], peer: str, obj) -> Job:
        """Run ``fn(*args)`` on the thread; never blocks."""
        job = Job(self._pool.submit(fn, *args), finish, peer, obj)
        self._jobs.append(job)
        return job

    def overdue(self) -> list[Job]:
        """The jobs still running after JOB_DEADLINE."""
        now = time.monotonic()
        return [j for j in self._jobs if not j.future.done() and now - j.started > JOB_DEADLINE]

    def take_ready(self) -> list[Job]:
        """The jobs whose preparation ended, taken off the queue (to be answered now)."""
        ready = [j for j in self._jobs if j.future.done()]
        for job in ready:
            self._jobs.remove(job)
        self.done += len(ready)
        return ready

    def cancel(self, job: Job) -> None:
        """Take a job off the queue; its result, if it comes, is dropped."""
        self._jobs.remove(job)
        job.future.cancel()
        self.done += 1

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
