"""What a newcomer reads first says what the code does (issue 27 #5): the numbers in `--help`
and the README against the code and a recorded bench, the package metadata `make setup`
builds from, and the README's note on pymavlink's graphing tools against the installed
matplotlib."""
import json
import re
import subprocess
import tomllib
from pathlib import Path

import matplotlib
import pytest
from matplotlib.axes import Axes

from microswarm.bridge.operator.dashboard import _header
from microswarm.bridge.status import FlightStatus, GroupStatus, VehicleStatus
from microswarm.cli import _parser
from microswarm.config import SCHEMA

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
TIMINGS = json.loads((ROOT / "tools" / "experiments" / "timings.json").read_text())


def _subparsers(parser, name=""):
    """(command name, parser) of every subcommand, nested ones included."""
    for a in parser._actions:                                   # noqa: SLF001 - argparse has no public walk
        if a.__class__.__name__ == "_SubParsersAction":
            for n, p in a.choices.items():
                full = f"{name} {n}".strip()
                yield full, p
                yield from _subparsers(p, full)


def test_every_default_quoted_in_help_is_the_option_s_default():
    """GIVEN every option of every subcommand whose help says "default: N" or "default N"
    WHEN N is compared with what argparse gives when the option is left out (or given bare,
    for an optional value such as --foxglove [PORT])
    THEN they are equal (an address like 127.0.0.1 is not a number; "default 0" of an option
    without a default is what the daemon takes for none)."""
    seen = 0
    for name, p in _subparsers(_parser()):
        for a in p._actions:                                     # noqa: SLF001
            for m in re.finditer(r"default:? (-?\d+(?:\.\d+)?)(?![\d.])", a.help or ""):
                value = float(m.group(1))
                given = a.const if a.default is None and a.const is not None else a.default
                if given is None:
                    assert value == 0, (name, a.option_strings, a.help)
                else:
                    assert value == float(given), (name, a.option_strings, a.help)
                seen += 1
    assert seen >= 10


def test_the_default_grid_spacing_is_quoted_from_the_configuration():
    """GIVEN the configuration's default grid spacing (layout.spacing, 0.5 m)
    WHEN `fly --help` and the README's command-line section describe the default layout
    THEN both give that spacing in cm (they said 35 cm, the paper's tightest grid)."""
    cm = round(100 * SCHEMA["layout"]["spacing"].default)
    fly = dict(_subparsers(_parser()))["fly"].format_help()
    assert re.search(rf"grid layout of {cm} cm\s+spacing", fly), fly[:600]
    assert "35 cm grid" not in fly
    assert re.search(rf"a grid of {cm} cm spacing", README)


def test_the_readme_and_run_all_give_the_recorded_experiment_times():
    """GIVEN the recorded run_all times (tools/experiments/timings.json: the full run and --quick)
    WHEN the README's and run_all's "about N min" figures are read
    THEN each is the recorded time rounded to a minute (the README said 25 and 11 min for the
    same run, and "about 2 min" for a quick run that took 5 of one core)."""
    full = round(TIMINGS["full"]["seconds"] / 60)
    quick = max(1, round(TIMINGS["quick"]["seconds"] / 60))
    m = re.search(r"make experiments +# every experiment and build/experiments/index\.md \(about (\d+) min\)", README)
    assert m and int(m.group(1)) == full
    m = re.search(r"EXPERIMENTS_FLAGS=--quick +# .*\(about (\d+) min\)", README)
    assert m and int(m.group(1)) == quick
    m = re.search(r"full\s+run \(about (\d+) minutes\)", README)
    assert m and int(m.group(1)) == full
    run_all = (ROOT / "tools" / "experiments" / "run_all.py").read_text()
    m = re.search(r"takes about (\d+) minutes", run_all)
    assert m and int(m.group(1)) == full
    m = re.search(r"`--quick` is a smoke run: every judged row passes \((\d+) of (\d+)\) in about (\d+) min", README)
    assert m and (int(m.group(1)), int(m.group(2))) == (TIMINGS["quick"]["rows_within"],
                                                        TIMINGS["quick"]["rows_judged"])
    assert int(m.group(3)) == quick


def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=False)


def test_the_recorded_quick_run_is_a_smoke_run_of_the_experiments_as_they_are():
    """GIVEN the recorded --quick run (tools/experiments/timings.json) and the git history
    WHEN its time, verdicts and commit are read
    THEN it took under 3 min of one core, every experiment of run_all ran, every judged row
    passed, and it was recorded on the experiments as they are: the recorded commit is in
    HEAD's history and no file of tools/experiments/ but timings.json differs from it (an
    experiment changed since makes the record stale, and this fails until it is re-timed)."""
    q = TIMINGS["quick"]
    assert q["seconds"] < 180 and not q["failed"] and q["rows_within"] == q["rows_judged"] > 0
    names = re.search(r"EXPERIMENTS = \(([^)]*)\)", (ROOT / "tools" / "experiments" / "run_all.py").read_text())
    assert set(q["wall_seconds_by_experiment"]) == set(re.findall(r'"(\w+)"', names.group(1)))
    if _git("rev-parse", "--git-dir").returncode != 0:
        pytest.skip("not a git checkout: the record's commit cannot be compared")
    assert _git("merge-base", "--is-ancestor", q["commit"], "HEAD").returncode == 0, q["commit"]
    changed = _git("diff", "--name-only", q["commit"], "--", "tools/experiments",
                   ":(exclude)tools/experiments/timings.json")
    assert changed.returncode == 0 and changed.stdout == "", f"changed since the timed commit: {changed.stdout}"


def _status(groups: int) -> FlightStatus:
    v = VehicleStatus(1, "g1", "m1", 0, "flying", "flying", (0.0, 0.0, 1.0), 0.01, 100.0, 50.0, 0.0, 2.0, 90)
    gs = [GroupStatus(f"g{k + 1}", [v] if k == 0 else [], 0.01, 0.005, 0.3, 10.0, 1.0) for k in range(groups)]
    return FlightStatus(1.0, 100.0, gs, [])


@pytest.mark.parametrize("groups, text", [(1, "1 vehicle in 1 group"), (2, "1 vehicle in 2 groups")])
def test_the_dashboard_counts_in_the_singular_and_the_plural(groups, text):
    """GIVEN one vehicle in one group, then in two groups
    WHEN the dashboard's header is drawn
    THEN it reads "1 vehicle in 1 group" / "... in 2 groups" (it said "1 groups")."""
    assert text in _header(_status(groups), 120).plain


def test_the_package_metadata_builds_without_setuptools_warnings():
    """GIVEN pyproject.toml
    WHEN its metadata is read as setuptools >= 77 reads it
    THEN the license is an SPDX string (a table is deprecated: a warning on every install), the
    build asks for a setuptools that reads it, every folder of the package holding Python
    (an __init__.py) or the airframe files is listed in packages (a missing one is a warning,
    and left out of a wheel), and each package-data pattern matches a file."""
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert isinstance(doc["project"]["license"], str) and doc["project"]["license"] == "MIT"
    assert any(re.fullmatch(r"setuptools>=(\d+)", r) and int(r.split(">=")[1]) >= 77
               for r in doc["build-system"]["requires"])
    st = doc["tool"]["setuptools"]
    dirs = st["package-dir"]
    listed = set(st["packages"])
    found = set()
    for package, folder in dirs.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            if "build" in init.relative_to(ROOT / folder).parts:
                continue
            rel = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((package, *rel)))
    found.add("microswarm.airframes")                         # TOML files only: a data package
    assert found <= listed, sorted(found - listed)
    for package, patterns in st["package-data"].items():
        folder = ROOT / dirs.get(package, package.replace("microswarm.", "microswarm/", 1).replace(".", "/"))
        for pattern in patterns:
            assert list(folder.glob(pattern)), (package, pattern)


def test_the_readme_note_on_mavgraph_matches_the_installed_matplotlib():
    """GIVEN pymavlink's mavgraph.py and the matplotlib of this venv
    WHEN the README's note (mavgraph needs matplotlib < 3.11, where plot_date went) is checked
    THEN mavgraph still calls plot_date (else the note is stale), matplotlib has plot_date
    exactly when it is older than the bound the note gives, and the note names the range."""
    import importlib.util
    mavgraph = importlib.util.find_spec("pymavlink.tools.mavgraph").origin   # importing it runs its argparse
    assert "plot_date" in Path(mavgraph).read_text()
    m = re.search(r'"matplotlib>=(\d+\.\d+),<(\d+)\.(\d+)"', README)
    assert m and "mavgraph.py" in README
    bound = (int(m.group(2)), int(m.group(3)))
    installed = tuple(int(x) for x in matplotlib.__version__.split(".")[:2])
    assert hasattr(Axes, "plot_date") == (installed < bound)
    floor = re.search(r'"matplotlib>=(\d+\.\d+)', README).group(1)
    assert floor in (ROOT / "pyproject.toml").read_text()     # the report's own floor
