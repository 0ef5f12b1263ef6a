"""Fig. 7 of Kushleyev et al. 2013 (sect. 4.3.1): rotor thrust against air speed and rotor
speed, from the plant's thrust model (eq. 7-8; bridge/loopback/plant.py ``rotor_thrust``,
docs/physics.md).

(a) thrust of one rotor against its climb speed V (air from above: positive) at several
rotor speeds, eq. 7 (momentum theory, extended through the vortex-ring state by
Leishman's inflow curve) and eq. 8 (blade elements) solved together, beside eq. 1's
k_F w^2; (b) the difference between the two, the "prediction error" of eq. 1 the paper
neglects "for moderate speeds (<= 2 m/s)".  Judged: at V = 0 the model is eq. 1 exactly
(the blade constants are derived from k_F), both equations hold at every solution (to
1e-6 N), thrust falls in climb and rises in descent at every rotor speed, and the thrust
range at the plotted rotor speeds covers the paper's 20 g.

Usage: .venv/bin/python tools/experiments/fig07.py [--out DIR] [--quick] [--seed N]
(--quick and --seed change nothing: no flight, no random draw.)
"""
from __future__ import annotations

import math
import sys

import numpy as np

import common
import virtual_flights as flights
from microswarm.airframe import GRAVITY, load_airframe
from microswarm.bridge.loopback.plant import rotor_thrust

NAME = "fig07"
TITLE = "Fig. 7: rotor thrust against air speed and rotor speed (eq. 7-8)"
GRAMS = 1000.0 / GRAVITY                # [g per N]


def residuals(af, w, V, F, v) -> tuple[float, float]:
    """Largest |eq. 7| and |eq. 8| residual [N] of solutions (F, v) at (w, V), where the
    momentum-theory form applies (outside the vortex-ring state -2 v_h < V < 0)."""
    A = math.pi * af.prop_radius ** 2
    vh = np.sqrt(np.maximum(F, 1e-12) / (2 * af.air_density * A))
    mt = (V >= 0) | (V <= -2 * vh)
    eq7 = F - 2 * af.air_density * A * v * np.abs(V + v)
    K = af.air_density * af.blade_lift_slope * af.blade_count * af.blade_chord * af.prop_radius ** 3 / 4
    eq8 = F - K * w ** 2 * (af.blade_pitch_tip - (V + v) / (w * af.prop_radius))
    return float(np.abs(eq7[mt]).max()), float(np.abs(eq8).max())


def run(out_dir, quick=False, seed=1) -> common.Result:
    af = load_airframe()
    w_h = af.hover_rotor_speed
    speeds = np.array([0.6, 0.8, 1.0, 1.2]) * w_h                 # rotor speeds [rad/s]
    V = np.linspace(-3.0, 3.0, 241)                              # climb speeds [m/s]
    W, VV = np.meshgrid(speeds, V, indexing="ij")
    F, v = rotor_thrust(W, VV, af)
    eq1 = af.k_f * W ** 2
    r7, r8 = residuals(af, W, VV, F, v)
    i0 = int(np.argmin(np.abs(V)))
    anchor = float(np.abs(F[:, i0] / eq1[:, i0] - 1).max())
    climb_falls = bool(np.all(np.diff(F[:, V >= 0], axis=1) < 0))
    descent_rises = bool(np.all(F[:, V < -0.5] > eq1[:, V < -0.5]))
    mod = np.abs(V) <= 2.0
    err_g = np.abs(F - eq1)[:, mod].max(axis=1) * GRAMS
    hover_row = int(np.argmin(np.abs(speeds - w_h)))
    f2 = float(rotor_thrust(w_h, 2.0, af)[0] / (af.k_f * w_h ** 2) - 1)
    fm1 = float(rotor_thrust(w_h, -1.0, af)[0] / (af.k_f * w_h ** 2) - 1)

    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    rpm = 60 / (2 * math.pi)
    for k, w in enumerate(speeds):
        line, = axes[0].plot(V, F[k] * GRAMS, label=f"{w * rpm:,.0f} rpm, eq. 7-8")
        axes[0].plot(V, eq1[k] * GRAMS, ls=":", color=line.get_color())
        axes[1].plot(V, (F[k] - eq1[k]) * GRAMS, color=line.get_color(), label=f"{w * rpm:,.0f} rpm")
    axes[0].set(title="(a) thrust of one rotor (dotted: eq. 1, k_F w^2)", xlabel="climb speed V [m/s]",
                ylabel="thrust [g]")
    axes[0].legend(fontsize=8)
    axes[1].axhspan(-1, 1, color="0.9", label="±1 g (the paper's fit error)")
    axes[1].set(title="(b) eq. 7-8 less eq. 1", xlabel="climb speed V [m/s]", ylabel="difference [g]")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    figure = flights.save_figure(fig, out_dir, NAME)

    span = (F.max() - F.min()) * GRAMS
    rows = [common.Row("eq. 7-8 at V = 0 against k_F w^2", "the model of eq. 1", anchor, "(relative)", "< 1e-6",
                       anchor < 1e-6),
            common.Row("largest eq. 7 / eq. 8 residual at the solutions", "both hold", max(r7, r8), "N", "< 1e-6",
                       max(r7, r8) < 1e-6),
            common.Row("thrust falls with climb speed at every rotor speed", "yes (Fig. 7a)", climb_falls, "",
                       "yes", climb_falls),
            common.Row("thrust above eq. 1 in descent (V < -0.5 m/s)", "yes (Fig. 7a)", descent_rises, "", "yes",
                       descent_rises),
            common.Row("thrust range plotted", "over 20 g", span, "g", ">= 20 g", bool(span >= 20.0)),
            common.Row("thrust change at hover speed, 2 m/s climb", "-", f2 * 100, "%", "-", None),
            common.Row("thrust change at hover speed, 1 m/s descent", "-", fm1 * 100, "%", "-", None),
            common.Row("largest eq. 7-8 less eq. 1 within ±2 m/s, hover speed", "neglected for <= 2 m/s",
                       float(err_g[hover_row]), "g", "-", None)]
    notes = ["the curves are the plant's thrust model; the paper's points are measurements on a bench and in "
             "flight, which loopback has no equivalent of", "climb speed: the rotor's speed along its axis "
             "relative to the air (the plant adds the wakes of the vehicles above when downwash is on)"]
    data = {"V_m_s": V, "rotor_speeds_rad_s": speeds, "thrust_N": F, "eq1_N": eq1}
    return common.Result(NAME, TITLE, rows, figure, notes, data)


if __name__ == "__main__":
    sys.exit(common.experiment_main(sys.modules[__name__]))
