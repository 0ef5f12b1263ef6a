"""An older revision of microswarm to measure beside the working tree, in the same run (the
benchmarks' ``--before REV``): the machine here is shared and noisy, so a figure is worth
quoting only as a ratio to the old code's, measured minutes apart, alternating.

:func:`tree_of` extracts the revision's package (``microswarm/`` with ``bridge/``, ``mocap/``
and ``planner/`` inside) into a directory of the temporary folder and builds its C libraries
as the Makefile builds them (every ``.c`` of each library's folder); the firmware and the
parameters are the working tree's (read by path).  A process with that directory first on
``PYTHONPATH`` (:func:`env_of`) imports the old code: the editable install's finder comes
after ``sys.path``.
"""
from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CC = ["cc", "-std=c99", "-O2", "-fPIC", "-shared"]
# each library: its folder in the package, the file it builds, extra flags
LIBRARIES = (("bridge/links/batch_io", "libmsio.so", []),
             ("bridge/mavlink/codec", "libmscodec.so", ["-isystem", str(ROOT / "firmware_c/build/mavlink")]),
             ("bridge/control/compiled", "libmscontrol.so", []),
             ("mocap/compiled", "libmsmocap.so", []))


def tree_of(rev: str) -> str:
    """The directory to put first on PYTHONPATH to run revision ``rev`` (built once, kept)."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", rev], capture_output=True, text=True,
                         check=True).stdout.strip()
    top = Path(tempfile.gettempdir()) / f"microswarm_{sha}"
    pkg = top / "microswarm"
    done = top / ".built"
    if done.exists():
        return str(top)
    top.mkdir(parents=True, exist_ok=True)
    for folder, dest in (("microswarm", top), ("bridge", pkg), ("mocap", pkg), ("planner", pkg)):
        arch = subprocess.run(["git", "-C", str(ROOT), "archive", sha, folder], capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(dest)], input=arch, check=True)
    for folder in ("firmware_c", "params"):
        if not (pkg / folder).exists():
            (pkg / folder).symlink_to(ROOT / folder)
    for folder, lib, flags in LIBRARIES:
        sources = sorted(str(c) for c in (pkg / folder).glob("*.c"))
        if sources:                            # a revision without this library has no sources for it
            (pkg / folder / "build").mkdir(exist_ok=True)
            subprocess.run(CC + flags + ["-o", str(pkg / folder / "build" / lib), *sources, "-lm"], check=True)
    done.touch()
    return str(top)


def env_of(tree: str | None) -> dict:
    """The environment of a process that runs ``tree``'s code (None: the working tree's)."""
    env = dict(os.environ)
    if tree:
        env["PYTHONPATH"] = tree + os.pathsep + env.get("PYTHONPATH", "")
    return env
