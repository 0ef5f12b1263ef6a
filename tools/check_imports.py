#!/usr/bin/env python3
"""Check the import contracts of pyproject.toml ([tool.importlinter]) with import-linter.

import-linter (through grimp) finds a package's modules by walking its folder, but
microswarm's sub-packages live in the top-level folders the users know (``bridge/``,
``mocap/``, ``planner/``; pyproject.toml's ``package-dir``).  This builds, in a temporary
directory, the tree the installed package has (``microswarm/bridge -> ../bridge``, ...) out
of symbolic links, and runs ``lint-imports`` on it.  Exit status: lint-imports' (0: every
contract kept).  Usage: tools/check_imports.py [lint-imports options, e.g. --verbose]
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    package_dir = cfg["tool"]["setuptools"]["package-dir"]      # {"microswarm.bridge": "bridge", ...}
    with tempfile.TemporaryDirectory(prefix="microswarm-imports-") as tmp:
        pkg = Path(tmp) / "microswarm"
        pkg.mkdir()
        for f in (ROOT / package_dir["microswarm"]).iterdir():
            if f.suffix == ".py":
                (pkg / f.name).symlink_to(f)
        for name, folder in package_dir.items():
            if name != "microswarm":
                (Path(tmp) / name.replace(".", "/")).symlink_to(ROOT / folder, target_is_directory=True)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([tmp, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        lint = Path(sys.executable).with_name("lint-imports")
        return subprocess.call([str(lint), "--no-cache", str(ROOT / "pyproject.toml"), *sys.argv[1:]],
                               env=env, cwd=tmp)


if __name__ == "__main__":
    sys.exit(main())
