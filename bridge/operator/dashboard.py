"""Terminal dashboard of a flight: one rich renderable per :class:`FlightStatus` snapshot.

The same view serves ``microswarm fly`` (live, through :class:`Dashboard`),
``microswarm replay`` (driven from a log) and plain-text output
(:func:`render_text`, for ``replay --headless``, non-tty output and tests).

Layout, top to bottom:

- header: title, flight time, mocap rate, and per group node its tick time, CPU and tick
  overruns so far ("NOW" while they go on);
- vehicles: one compact row per vehicle.  When ``max_rows`` limits the table, the
  most interesting vehicles come first (failed / failsafe / terminated, then link or
  tracking lost, then the largest position error) and a line says how many are hidden;
- groups: vehicle count, formation error e_f and local error e_l (eq. 10), worst e_l
  first when limited;
- events: the most recent ones, newest first, with the count of older ones hidden; one text
  from several vehicles at once is one line ("vehicles 1-37, 40-250").

A flight of more than ``EVERY_VEHICLE_UP_TO`` vehicles is shown by group instead: one line
per group, the worst groups first, with its states, flags and its worst vehicle's error,
rates, loss and battery (the vehicle's id beside each) and its worst vehicles' ids; then
the ``WORST_SHOWN`` most interesting vehicles' rows; then the events.

Rendering is pure: :func:`render` reads the snapshot and touches nothing else.
"""
from __future__ import annotations

import io
import threading
import time

from rich import box
from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.table import Table
from rich.text import Text

from microswarm.bridge.events import EventKind
from microswarm.bridge.status import Event, FlightStatus, GroupStatus, VehicleStatus, merge_vehicle_events
from microswarm.onboard import FwState

EVENTS_SHOWN = 12                 # events in the pane
EVERY_VEHICLE_UP_TO = 40          # vehicles shown one row each; a larger flight is shown by group
WORST_SHOWN = 10                  # vehicle rows of a flight shown by group (the most interesting)
WORST_NAMED = 3                   # vehicle ids on a group's line, the most interesting first
NARROW_WIDTH = 140                # [columns] below this: narrow vehicle columns (fit 110), groups and events stacked
LOSS_WARN = 0.05                  # telemetry loss ratio shown in yellow above this
LOSS_BAD = 0.20                   # ... and in red above this (the swarm issue's radio-loss test uses 20 %)
BATTERY_LOW = 20                  # [%] shown in red at or below this
FLAGS_LEGEND = "flags: LINK link lost, TRACK tracking lost, FW-FS / FW-TERM firmware in failsafe / terminated"
MISSING = "-"                     # shown for a value not known yet (no pose, no setpoint, battery -1)

STATE_STYLES = {
    "flying": "bold green",
    "failsafe": "bold red", "terminated": "bold red", "failed": "bold red",
    "taking off": "yellow", "landing": "yellow", "armed": "cyan",
    "disarmed": "dim",
}
_STOPPED = ("failsafe", "terminated", "failed")                 # host phases
_FW_STOPPED = (FwState.FAILSAFE, FwState.TERMINATED)            # firmware states (microswarm/onboard.toml)


def event_style(kind: EventKind) -> str:
    """An event row's colour, from its kind: a failsafe ending red, a warning yellow."""
    return "bold red" if kind.failsafe else "yellow" if kind.warning else ""


# -- cells --------------------------------------------------------------------------

def _count(n: int, word: str) -> str:
    """``1 group``, ``4 groups``."""
    return f"{n} {word}{'' if n == 1 else 's'}"


def _num(value: float | None, fmt: str, scale: float = 1.0) -> str:
    """``value * scale`` formatted, or ``MISSING`` for None."""
    return MISSING if value is None else format(value * scale, fmt)


def _state_cell(v: VehicleStatus) -> tuple[str, str]:
    """The host state, coloured by ``STATE_STYLES``.  Cells are ``(text, style)``."""
    return v.state, STATE_STYLES.get(v.state, "")


def _flags_cell(v: VehicleStatus) -> tuple[str, str]:
    """Short codes (see ``FLAGS_LEGEND``): link lost, tracking lost, firmware stopped while the host thinks not."""
    flags = []
    if v.link_lost:
        flags.append("LINK")
    if v.tracking_lost:
        flags.append("TRACK")
    if v.fw_state in _FW_STOPPED and v.fw_state != v.state:
        flags.append("FW-TERM" if v.fw_state == FwState.TERMINATED else "FW-FS")
    return " ".join(flags), "bold white on red" if flags else ""


def _loss_cell(v: VehicleStatus) -> tuple[str, str]:
    return f"{100 * v.loss:.1f}", "red" if v.loss > LOSS_BAD else "yellow" if v.loss > LOSS_WARN else ""


def _battery_cell(v: VehicleStatus) -> tuple[str, str]:
    if v.battery < 0:
        return MISSING, ""
    return str(v.battery), "red" if v.battery <= BATTERY_LOW else ""


def _interest(v: VehicleStatus) -> tuple:
    """Sort key, most interesting first: stopped, then lost, then largest error, then by id."""
    rank = 0 if v.state in _STOPPED or v.fw_state in _FW_STOPPED else 1 if (v.link_lost or v.tracking_lost) else 2
    return (rank, -(v.error_m or 0.0), v.sysid)


# -- sections -----------------------------------------------------------------------

def _node_lines(groups: list[GroupStatus], width: int | None) -> list[Text]:
    """``name tick [ms] cpu [%]`` per group node, with its tick overruns if any ("NOW", in
    red, while they go on), packed into lines of ``width`` (default 160) columns.

    Packed here rather than left to rich's word wrap, which would split an entry across lines.
    """
    lines, line = [], Text("nodes")
    seen = set()
    for g in groups:
        if g.node and g.node != g.name:   # a worker hosting groups: one entry for it
            if g.node in seen:
                continue
            seen.add(g.node)
            hosted = sum(1 for x in groups if x.node == g.node)
            entry = f"  {g.node} ({hosted} group{'s' if hosted > 1 else ''}) {g.tick_ms:.2f} ms {g.cpu_percent:.0f}%"
        else:
            entry = f"  {g.name} {g.tick_ms:.2f} ms {g.cpu_percent:.0f}%"
        over = f" overruns {g.overruns}{' NOW' if g.overrunning else ''}" if g.overruns else ""
        if len(line) + len(entry) + len(over) > (width or 160) and line.plain.strip():
            lines.append(line)
            line = Text("     ")
        line.append(entry)
        line.append(over, style="bold red" if g.overrunning else "yellow")
    return lines + [line]


def _header(status: FlightStatus, width: int | None) -> Text:
    """Title, flight time, mocap rate, then tick time, CPU and overruns per group node."""
    minutes, seconds = divmod(status.t, 60.0)
    head = Text()
    head.append(f"{status.title}", style="bold")
    head.append(f"   t {int(minutes):02d}:{seconds:04.1f}   mocap {status.mocap_hz:.0f} Hz"
                f"   {_count(len(status.vehicles), 'vehicle')} in {_count(len(status.groups), 'group')}")
    for line in _node_lines(status.groups, width):
        head.append("\n")
        head.append_text(line)
    return head


def _plain(fn):
    """A cell of unstyled text from ``fn(v) -> str``."""
    return lambda v: (fn(v), "")


def _pos(i: int):
    """Cell of position axis ``i`` [m]."""
    return _plain(lambda v: MISSING if v.pos is None else f"{v.pos[i]:+.2f}")


# (header, justify, cell) per column; the narrow layout merges radio and position and shortens headers.
_COMMON_HEAD = [("id", "right", _plain(lambda v: str(v.sysid))), ("group", "left", _plain(lambda v: v.group))]
_COMMON_TAIL = [("state", "left", _state_cell), ("flags", "left", _flags_cell)]
_ERROR = _plain(lambda v: _num(v.error_m, ".1f", 100.0))
_RATES = [("sp [Hz]", "right", _plain(lambda v: f"{v.setpoint_hz:.0f}")),
          ("tm [Hz]", "right", _plain(lambda v: f"{v.telemetry_hz:.0f}")),
          ("loss [%]", "right", _loss_cell),
          ("age [ms]", "right", _plain(lambda v: _num(v.setpoint_age_ms, ".1f"))),
          ("batt [%]", "right", _battery_cell)]
WIDE_COLUMNS = (_COMMON_HEAD
                + [("module", "left", _plain(lambda v: v.radio_module)), ("ch", "right", _plain(lambda v: str(v.channel)))]
                + _COMMON_TAIL
                + [(f"{axis} [m]", "right", _pos(i)) for i, axis in enumerate("xyz")]
                + [("err [cm]", "right", _ERROR)] + _RATES)
NARROW_COLUMNS = (_COMMON_HEAD
                  + [("radio", "left", _plain(lambda v: f"{v.radio_module}/{v.channel}"))]
                  + _COMMON_TAIL
                  + [("x y z [m]", "right", _plain(lambda v: " ".join(_pos(i)(v)[0] for i in range(3)))),
                     ("err", "right", _ERROR)]
                  + [(h.split()[0], j, f) for h, j, f in _RATES])
NARROW_LEGEND = "err [cm], sp/tm [Hz], loss [%], age [ms], batt [%]"
COLUMN_GAP = "  "


def _table(**options) -> Table:
    """A compact table: a rule under the header, no borders, two spaces between columns (pad + separator)."""
    return Table(box=box.SIMPLE_HEAD, padding=(0, 1, 0, 0), pad_edge=False, show_edge=False,
                 title_justify="left", caption_justify="left", **options)


def _lines(columns, items, notes: list[str]) -> Text:
    """A table of fixed-width lines in one :class:`Text`: bold header, rule, a line per item, notes.

    Used for the vehicles and groups instead of a rich ``Table``, which measures and pads
    every cell through rich's layout: a 200-vehicle frame cost 270 ms with tables and 20 ms
    with lines.  Lines too long for the terminal are cut with an ellipsis, never wrapped,
    so an item stays one line.  ``columns`` are ``(header, justify, cell)`` with
    ``cell(item) -> (text, style)``.
    """
    cells = [[cell(item) for _, _, cell in columns] for item in items]
    widths = [max([len(h)] + [len(row[c][0]) for row in cells]) for c, (h, _, _) in enumerate(columns)]
    out = Text(no_wrap=True, overflow="ellipsis")
    out.append(COLUMN_GAP.join(h.rjust(w) if j == "right" else h.ljust(w)
                               for (h, j, _), w in zip(columns, widths)) + "\n", style="bold")
    out.append("\u2500" * (sum(widths) + len(COLUMN_GAP) * (len(widths) - 1)))
    for row in cells:
        out.append("\n")
        for c, ((text, style), (_, justify, _), w) in enumerate(zip(row, columns, widths)):
            out.append(COLUMN_GAP if c else "")
            out.append(text.rjust(w) if justify == "right" else text.ljust(w), style=style or None)
    for note in notes:
        out.append("\n" + note, style="dim")
    return out


def _vehicle_table(status: FlightStatus, max_rows: int | None, narrow: bool) -> Text:
    """One line per vehicle; at most ``max_rows`` lines, most interesting first, when limited."""
    vehicles = status.vehicles
    if max_rows is not None and len(vehicles) > max_rows:
        vehicles = sorted(vehicles, key=_interest)[:max(max_rows, 0)]
    notes = [FLAGS_LEGEND, NARROW_LEGEND] if narrow else [FLAGS_LEGEND]
    if len(vehicles) < len(status.vehicles):
        notes.insert(0, f"{len(status.vehicles) - len(vehicles)} of {len(status.vehicles)} vehicles hidden"
                     " (most interesting shown first)")
    return _lines(NARROW_COLUMNS if narrow else WIDE_COLUMNS, vehicles, notes)


GROUP_COLUMNS = [("group", "left", _plain(lambda g: g.name)),
                 ("vehicles", "right", _plain(lambda g: str(len(g.vehicles)))),
                 ("e_f [cm]", "right", _plain(lambda g: _num(g.formation_error_m, ".1f", 100.0))),
                 ("e_l [cm]", "right", _plain(lambda g: _num(g.local_error_m, ".1f", 100.0)))]


def _group_table(groups: list[GroupStatus], max_rows: int | None) -> Text:
    """Per group: vehicles, e_f and e_l (eq. 10) [cm]; worst e_l first when limited to ``max_rows``."""
    shown = groups
    if max_rows is not None and len(groups) > max_rows:
        shown = sorted(groups, key=lambda g: -(g.local_error_m or 0.0))[:max(max_rows, 0)]
    notes = [f"{len(groups) - len(shown)} groups hidden"] if len(shown) < len(groups) else []
    return _lines(GROUP_COLUMNS, shown, notes)


# -- a large flight, by group ---------------------------------------------------------

def _group_interest(g: GroupStatus) -> tuple:
    """Sort key of a group, worst first: its most interesting vehicle's (see ``_interest``)."""
    return min((_interest(v) for v in g.vehicles), default=(3, 0.0, 0))


def _states_cell(g: GroupStatus) -> tuple[str, str]:
    """How many vehicles are in each host state, stopped ones first: ``flying 4, failsafe 1``."""
    counts: dict[str, int] = {}
    for v in g.vehicles:
        counts[v.state] = counts.get(v.state, 0) + 1
    order = sorted(counts, key=lambda s: (s not in _STOPPED, -counts[s], s))
    if not order:
        return MISSING, ""
    return ", ".join(f"{s} {counts[s]}" for s in order), STATE_STYLES.get(order[0], "")


def _flag_counts_cell(g: GroupStatus) -> tuple[str, str]:
    """How many vehicles carry each flag (``FLAGS_LEGEND``): ``LINK 1 TRACK 2``."""
    counts: dict[str, int] = {}
    for v in g.vehicles:
        for f in _flags_cell(v)[0].split():
            counts[f] = counts.get(f, 0) + 1
    return " ".join(f"{f} {k}" for f, k in counts.items()), "bold white on red" if counts else ""


def _extreme(value, worst=max, fmt: str = ".0f", scale: float = 1.0):
    """Cell of the group's worst ``value(v)`` (``worst`` of them) and, beside it, its vehicle's id."""
    def cell(g: GroupStatus) -> tuple[str, str]:
        known = [(value(v), v.sysid) for v in g.vehicles if value(v) is not None]
        if not known:
            return MISSING, ""
        x, sysid = worst(known, key=lambda xs: (xs[0], -xs[1]) if worst is max else xs)
        if all(format(y * scale, fmt) == format(x * scale, fmt) for y, _ in known):
            return format(x * scale, fmt), ""       # every vehicle alike: no worst one to name
        return f"{format(x * scale, fmt)} ({sysid})", ""
    return cell


def _worst_named(g: GroupStatus) -> tuple[str, str]:
    """The ids of the group's ``WORST_NAMED`` most interesting vehicles, most interesting first."""
    return " ".join(str(v.sysid) for v in sorted(g.vehicles, key=_interest)[:WORST_NAMED]), ""


BY_GROUP_COLUMNS = [("group", "left", _plain(lambda g: g.name)),
                    ("node", "left", _plain(lambda g: g.node or MISSING)),
                    ("vehicles", "right", _plain(lambda g: str(len(g.vehicles)))),
                    ("states", "left", _states_cell),
                    ("flags", "left", _flag_counts_cell),
                    ("e_f [cm]", "right", _plain(lambda g: _num(g.formation_error_m, ".1f", 100.0))),
                    ("e_l [cm]", "right", _plain(lambda g: _num(g.local_error_m, ".1f", 100.0))),
                    ("err max [cm]", "right", _extreme(lambda v: v.error_m, max, ".1f", 100.0)),
                    ("sp min [Hz]", "right", _extreme(lambda v: v.setpoint_hz, min)),
                    ("tm min [Hz]", "right", _extreme(lambda v: v.telemetry_hz, min)),
                    ("loss max [%]", "right", _extreme(lambda v: v.loss, max, ".1f", 100.0)),
                    ("batt min [%]", "right", _extreme(lambda v: v.battery if v.battery >= 0 else None, min)),
                    ("worst", "left", _worst_named)]
NARROW_BY_GROUP_COLUMNS = [(h.split()[0] if h != "vehicles" else "n", j, f) for h, j, f in BY_GROUP_COLUMNS
                           if h not in ("node", "e_f [cm]", "e_l [cm]")]
NARROW_BY_GROUP_LEGEND = "err [cm], sp/tm [Hz], loss [%], batt [%]: the group's worst, its vehicle's id in ()"
BY_GROUP_LEGEND = "(id): the vehicle of the worst value; worst: the group's most interesting vehicles, worst first"


def _by_group_table(groups: list[GroupStatus], max_rows: int | None, narrow: bool) -> Text:
    """One line per group, the worst groups first (their most interesting vehicle's rank),
    at most ``max_rows`` of them, with the count hidden."""
    shown = sorted(groups, key=_group_interest)
    if max_rows is not None and len(shown) > max_rows:
        shown = shown[:max(max_rows, 0)]
    notes = [f"{len(groups) - len(shown)} groups hidden (worst shown first)"] if len(shown) < len(groups) else []
    notes.append(NARROW_BY_GROUP_LEGEND if narrow else BY_GROUP_LEGEND)
    columns = NARROW_BY_GROUP_COLUMNS if narrow else BY_GROUP_COLUMNS
    if not any(g.node and g.node != g.name for g in groups):      # each group its own node: no node column
        columns = [c for c in columns if c[0] != "node"]
    return _lines(columns, shown, notes)


def _events_table(events: list[Event], max_events: int, total: int | None = None,
                  vehicles: int | None = None) -> Table:
    """The last ``max_events`` events, newest first (``events`` is in flight-time order, the
    latest ``total`` events of the flight); one text from several of the flight's ``vehicles``
    at once is one line (``merge_vehicle_events``)."""
    total = len(events) if total is None else total
    merged = merge_vehicle_events(events, vehicles)
    recent = merged[-max_events:] if max_events > 0 else []
    table = _table(title="events, newest first")
    table.add_column(Text("t [s]"), justify="right", no_wrap=True)
    table.add_column("source", no_wrap=True)
    table.add_column("text")
    for e, _ in reversed(recent):
        table.add_row(f"{e.t:.2f}", e.source, e.text, style=event_style(e.kind) or None)
    hidden = total - sum(k for _, k in recent)
    if hidden > 0:
        table.caption = f"{hidden} older events hidden"
    return table


def render(status: FlightStatus, width: int | None = None, *, max_rows: int | None = None,
           max_group_rows: int | None = None, max_events: int = EVENTS_SHOWN) -> RenderableType:
    """The dashboard of one snapshot, as a rich renderable.  Pure; does not block.

    Args:
        status: the snapshot to show.
        width: the terminal width [columns] it will be drawn at; below ``NARROW_WIDTH`` the
            vehicle table merges radio and position columns and the group and event panes are
            stacked instead of side by side.  None: the wide layout.
        max_rows: at most this many vehicle rows, most interesting first, with the count
            hidden; None shows every vehicle in snapshot order (a flight of more than
            ``EVERY_VEHICLE_UP_TO``: the ``WORST_SHOWN`` most interesting).
        max_group_rows: the same for the group table (by group: the worst groups first).
        max_events: the number of most recent events shown.
    """
    narrow = width is not None and width < NARROW_WIDTH
    events = _events_table(status.events, max_events, status.events_total, len(status.vehicles))
    if len(status.vehicles) > EVERY_VEHICLE_UP_TO:       # by group, then the worst vehicles
        rows = WORST_SHOWN if max_rows is None else max_rows
        return Group(_header(status, width), Text(), _by_group_table(status.groups, max_group_rows, narrow), Text(),
                     _vehicle_table(status, rows, narrow), Text(), events)
    groups = _group_table(status.groups, max_group_rows)
    if narrow:
        bottom: RenderableType = Group(groups, events)
    else:
        bottom = Table.grid(padding=(0, 4))
        bottom.add_row(groups, events)
    return Group(_header(status, width), Text(), _vehicle_table(status, max_rows, narrow), bottom)


def render_text(status: FlightStatus, width: int = 160, **limits) -> str:
    """The dashboard of one snapshot as plain text, ``width`` columns wide; every vehicle by default.

    ``limits`` are :func:`render`'s ``max_rows``, ``max_group_rows``, ``max_events``.
    """
    console = Console(record=True, width=width, file=io.StringIO(), color_system=None)
    console.print(render(status, width, **limits))
    return console.export_text()


def fit_limits(status: FlightStatus, width: int, height: int, max_events: int = EVENTS_SHOWN) -> dict:
    """:func:`render`'s row limits for a terminal of ``width`` x ``height`` [columns, lines].

    The group and event panes get a share of the height, the vehicles the rest, at least one
    row (by group: the events their share, the worst vehicles at most ``WORST_SHOWN`` rows and
    at most half of what is left, the groups the rest).  A terminal too short even for that
    (many groups' node lines on a narrow screen) overflows; ``Live`` then crops the bottom
    with an ellipsis.
    """
    header = 2 + len(_node_lines(status.groups, width))           # title, node lines, blank line
    stacked = width < NARROW_WIDTH
    share = max(3, height // (6 if stacked else 4))               # rows per bottom pane
    if len(status.vehicles) > EVERY_VEHICLE_UP_TO:
        events = min(len(merge_vehicle_events(status.events, len(status.vehicles))), max_events, share)
        left = height - header - (3 + events + 1) - 1             # events: title, header, rule, rows, "hidden"
        left -= (2 + 2 + 1) + (2 + 3 + 1)                         # groups, vehicles: header, rule, notes, blank
        rows = max(1, min(WORST_SHOWN, len(status.vehicles), left // 2))
        return {"max_rows": rows, "max_group_rows": max(1, min(len(status.groups), left - rows)),
                "max_events": max(events, 1)}
    groups, events = min(len(status.groups), share), min(len(status.events), max_events, share)
    group_lines = 2 + groups + 1                                  # header, rule, rows, "hidden"
    event_lines = 3 + events + 1                                  # title, header, rule, rows, "hidden"
    bottom = group_lines + event_lines if stacked else max(group_lines, event_lines)
    vehicle_overhead = 2 + 3                                      # header, rule; up to 3 notes
    return {"max_rows": max(height - header - bottom - vehicle_overhead - 1, 1),
            "max_group_rows": groups, "max_events": max(events, 1)}


# -- live view ----------------------------------------------------------------------

class Dashboard:
    """A live terminal view of the latest snapshot, redrawn at most ``refresh_hz`` times a second.

    :meth:`update` only stores the snapshot and wakes a background thread, which renders
    and draws it.  Rendering 200 vehicles costs milliseconds of Python, too much for a
    caller that must keep its own rate; a thread keeps that cost off the caller's timing
    (it still shares the GIL, but the 100 Hz loops run in the group-node processes, not here).
    Snapshots that arrive faster than the refresh rate are dropped: only the newest is drawn.

    Use as a context manager::

        with Dashboard() as dash:
            dash.update(status)       # from the control path, ~5 Hz

    On a terminal the vehicle table is cut to fit its height (most interesting first);
    on a file or pipe, rich's ``Live`` prints only the final frame, in full, on exit.
    """

    def __init__(self, console: Console | None = None, refresh_hz: float = 4.0, screen: bool = False,
                 max_events: int = EVENTS_SHOWN):
        """``console``: where to draw (default: a new one on stdout); ``refresh_hz``: redraw limit [Hz]."""
        self.console = console if console is not None else Console()
        self.refresh_period = 1.0 / refresh_hz        # [s]
        self.max_events = max_events
        self.frames = 0                                # frames drawn, for the caller's statistics
        self.last_error: Exception | None = None       # the last render failure, shown in place of a frame
        self._live = Live(console=self.console, auto_refresh=False, screen=screen, transient=False)
        self._latest: FlightStatus | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def update(self, status: FlightStatus) -> None:
        """Hand over the newest snapshot.  Never blocks: stores a reference and returns.

        The caller must not mutate ``status`` afterwards (give each update a fresh snapshot).
        """
        self._latest = status
        self._wake.set()

    def _draw(self) -> None:
        status = self._latest
        if status is None:
            return
        try:
            limits = (fit_limits(status, *self.console.size, self.max_events) if self.console.is_terminal
                      else {"max_events": self.max_events})       # a file or pipe gets everything
            frame = render(status, self.console.width, **limits)
        except Exception as exc:       # a bad snapshot must not kill the view; show why instead
            self.last_error = exc
            frame = Text(f"dashboard: cannot render snapshot at t={getattr(status, 't', '?')}: {exc!r}",
                         style="bold red")
        self._live.update(frame, refresh=True)
        self.frames += 1

    def _run(self) -> None:
        """Background thread: draw the newest snapshot, then sleep out the refresh period."""
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            if self._stop.is_set():
                break
            started = time.monotonic()
            self._draw()
            self._stop.wait(max(0.0, self.refresh_period - (time.monotonic() - started)))

    def __enter__(self) -> Dashboard:
        self._live.start()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="dashboard", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc_info) -> None:
        """Stop the thread, draw the final snapshot and release the terminal."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._draw()
        self._live.stop()


def _dashboard_main(snapshots, refresh_hz: float, ready=None, nice: int = 0) -> None:
    """Entry point of :class:`DashboardProcess`'s child: draw what arrives until None."""
    import os
    import queue
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C is the daemon's to handle
    try:
        os.nice(nice)
    except OSError:
        pass
    with Dashboard(refresh_hz=refresh_hz) as dash:
        if ready is not None:
            ready.set()
        while True:
            try:
                status = snapshots.get(timeout=1.0)
            except queue.Empty:
                continue
            if status is None:
                return
            dash.update(status)


class DashboardProcess:
    """The same live view, rendered and drawn in a process of its own, so that neither its
    CPU nor the GIL is taken from the daemon's loop.  :meth:`update` pickles the snapshot
    onto a queue of one and never blocks: a snapshot that finds the queue full replaces
    nothing and is dropped (the view is a few Hz; the next one comes soon).  On exit the
    final snapshot is drawn and the terminal released."""

    FINAL_TIMEOUT = 3.0   # [s] to hand over the final snapshot and let the child draw it
    READY_TIMEOUT = 15.0  # [s] for the child's interpreter to start (a loaded machine) before the flight does
    NICE = 10             # the view yields the CPU to the flight: it is a few Hz and may lag

    def __init__(self, refresh_hz: float = 4.0):
        import multiprocessing as mp
        ctx = mp.get_context("spawn")       # a clean interpreter, whatever threads the daemon has
        self._queue = ctx.Queue(maxsize=1)
        self._ready = ctx.Event()
        self._process = ctx.Process(target=_dashboard_main, args=(self._queue, refresh_hz, self._ready, self.NICE),
                                    name="microswarm-dashboard", daemon=True)
        self.dropped = 0                     # snapshots not handed over (the child was busy)
        self._final: FlightStatus | None = None   # drawn last (final())

    def update(self, status: FlightStatus) -> None:
        import queue
        try:
            self._queue.put_nowait(status)
        except queue.Full:
            self.dropped += 1

    def __enter__(self) -> DashboardProcess:
        """Start the view and wait until its interpreter is up (its imports take a core for a
        second: overlapping the flight's start, they delayed the mocap by 130 ms with 20
        vehicles); a view that does not start in READY_TIMEOUT is flown without."""
        self._process.start()
        self._ready.wait(self.READY_TIMEOUT)
        return self

    def final(self, status: FlightStatus) -> None:
        """The snapshot to draw last, when the view closes."""
        self._final = status

    def __exit__(self, *exc_info) -> None:
        import queue
        deadline = time.monotonic() + self.FINAL_TIMEOUT
        for item in ([self._final] if self._final is not None else []) + [None]:     # None: draw, release, exit
            try:
                self._queue.put(item, timeout=max(0.01, deadline - time.monotonic()))
            except queue.Full:
                break
        self._process.join(timeout=max(0.1, deadline - time.monotonic()))
        if self._process.is_alive():
            self._process.terminate()
        self._queue.close()
