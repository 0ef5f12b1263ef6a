"""Draw the 3D scene of a flight's MCAP export (``microswarm export LOGDIR --mcap FILE``) with
matplotlib, as Foxglove's 3D panel shows it: the room and obstacles of ``/room``, and from
the ``/scene`` message at one instant each vehicle's box, trail and reference.  The picture
is read from the MCAP file alone (the `mcap` reader, protobuf decoded from the file's own
schemas), so it shows what Foxglove is given.

Usage: .venv/bin/python tools/foxglove_scene_png.py FILE.mcap --out docs/foxglove_scene.png [--at SECONDS]
(``--at``: seconds after the first /scene message; default: the instant the trails are longest).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def read_scene(path: Path):
    """(room lines [(24, 3)], obstacles [(centre, size)], scene messages [(t [s], SceneUpdate)])."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    room, obstacles, scene = [], [], []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, msg in reader.iter_decoded_messages(topics=["/room", "/scene"]):
            if channel.topic == "/room" and not room:
                for e in msg.entities:
                    for line in e.lines:
                        room.append(np.array([[p.x, p.y, p.z] for p in line.points]))
                    for c in e.cubes:
                        obstacles.append((np.array([c.pose.position.x, c.pose.position.y, c.pose.position.z]),
                                          np.array([c.size.x, c.size.y, c.size.z])))
            elif channel.topic == "/scene":
                scene.append((message.log_time * 1e-9, msg))
    scene.sort(key=lambda m: m[0])
    return room, obstacles, scene


def _box_faces(centre, size):
    lo, hi = centre - size / 2, centre + size / 2
    x = [lo[0], hi[0]]
    y = [lo[1], hi[1]]
    z = [lo[2], hi[2]]
    return [[(x[0], y[0], z[k]), (x[1], y[0], z[k]), (x[1], y[1], z[k]), (x[0], y[1], z[k])] for k in (0, 1)] + \
        [[(x[k], y[0], z[0]), (x[k], y[1], z[0]), (x[k], y[1], z[1]), (x[k], y[0], z[1])] for k in (0, 1)] + \
        [[(x[0], y[k], z[0]), (x[1], y[k], z[0]), (x[1], y[k], z[1]), (x[0], y[k], z[1])] for k in (0, 1)]


def draw(path: Path, out: Path, at: float | None) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    room, obstacles, scene = read_scene(path)
    if not scene:
        raise SystemExit(f"{path}: no /scene message")
    t0 = scene[0][0]
    if at is None:                    # the instant whose trails are longest: the swarm in motion
        lengths = [sum(np.linalg.norm(np.diff([[p.x, p.y, p.z] for p in e.lines[0].points], axis=0), axis=1).sum()
                       for e in m.entities if e.lines) for _, m in scene]
        k = int(np.argmax(lengths))
    else:
        k = int(np.argmin([abs(t - t0 - at) for t, _ in scene]))
    t, msg = scene[k]
    fig = plt.figure(figsize=(13.0, 7.0), dpi=100)
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    for line in room:
        for a, b in zip(line[0::2], line[1::2]):
            ax3.plot(*zip(a, b), color="0.6", lw=0.8)
            if a[2] == b[2] == line[:, 2].min():
                ax2.plot([a[0], b[0]], [a[1], b[1]], color="0.6", lw=0.8)
    for centre, size in obstacles:
        ax3.add_collection3d(Poly3DCollection(_box_faces(centre, size), facecolor=(0.8, 0.3, 0.2, 0.35),
                                              edgecolor=(0.6, 0.2, 0.1, 0.6), lw=0.5))
        lo = centre - size / 2
        ax2.add_patch(plt.Rectangle(lo[:2], size[0], size[1], color=(0.8, 0.3, 0.2, 0.5)))
    n = 0
    for e in msg.entities:
        for line in e.lines:
            tr = np.array([[p.x, p.y, p.z] for p in line.points])
            c = (line.color.r, line.color.g, line.color.b)
            ax3.plot(tr[:, 0], tr[:, 1], tr[:, 2], color=c, lw=1.0, alpha=0.7)
            ax2.plot(tr[:, 0], tr[:, 1], color=c, lw=1.0, alpha=0.7)
        for s in e.spheres:
            p = s.pose.position
            ax3.scatter([p.x], [p.y], [p.z], color=(0.2, 0.8, 0.2), s=10, depthshade=False)
            ax2.scatter([p.x], [p.y], color=(0.2, 0.8, 0.2), s=10, zorder=3)
        for cube in e.cubes:
            p, c = cube.pose.position, (cube.color.r, cube.color.g, cube.color.b)
            ax3.scatter([p.x], [p.y], [p.z], color=c, marker="s", s=30, depthshade=False)
            ax2.scatter([p.x], [p.y], color=c, marker="s", s=30, zorder=4)
            ax2.annotate(e.id.replace("vehicle", ""), (p.x, p.y), xytext=(4, 4), textcoords="offset points",
                         fontsize=7)
            n += 1
    ax3.set(xlabel="x [m] (east)", ylabel="y [m] (north)", zlabel="z [m] (up)")
    if room:
        lo, hi = np.min([r.min(axis=0) for r in room], axis=0), np.max([r.max(axis=0) for r in room], axis=0)
        ax3.set_box_aspect(hi - lo)
        ax2.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]))
    ax3.view_init(elev=28, azim=-60)
    ax2.set_aspect("equal")
    ax2.set(xlabel="x [m] (east)", ylabel="y [m] (north)", title="top view")
    ax2.grid(alpha=0.3)
    ax3.set_title("3D scene")
    fig.suptitle(f"{path.name}: {n} vehicles at {t - t0:.1f} s of /scene, each with its last 3 s of trail and its "
                 "reference (green);\nthe room and the obstacles of /room")
    fig.tight_layout(rect=(0.0, 0.03, 1.0, 0.94))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return f"{out}: {n} vehicles at {t - t0:.1f} s"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="foxglove_scene_png", description=__doc__.split("\n\n")[0])
    ap.add_argument("mcap", type=Path, metavar="FILE.mcap")
    ap.add_argument("--out", type=Path, required=True, metavar="PNG")
    ap.add_argument("--at", type=float, default=None, metavar="SECONDS")
    args = ap.parse_args(argv)
    print(draw(args.mcap, args.out, args.at))
    return 0


if __name__ == "__main__":
    sys.exit(main())
