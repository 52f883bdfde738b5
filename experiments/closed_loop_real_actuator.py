"""README result 5 (closed loop): the letter's controller on a plant fitted to the real actuator.

The letter's observer and controller are designed for classical Bouc-Wen with Table I set 1
(``configs/paper.toml``); they keep that model here (``LoopParams.model``). The true plant is
replaced by the free-motion actuator fitted to the measured piezo record
(``experiments/compare_piezo.py``, read from its ``compare.json``), put in contact with set 1's
object (SPEC §1):

    alpha2 rho' + alpha1 rho = d_p u + d2 u^2 - h - p F,   c_ob rho' + k_ob rho = F,
    h' = A u' - B |u'| |h|^(n-1) h - Gamma u' |h|^n,

with alpha1 = 1, alpha2, d_p = k + A, A = a/B, B, Gamma (and n, d2) from the displacement fit
(h in um in both: unit coefficient of h), and p = 1.3 um/mN, c_ob = 1 mN s/um, k_ob = 1/3.738
mN/um from set 1 (the record has no contact force, so the object and the compliance p cannot
come from it). Plants: the nominal set 1 (plant = model, the letter's case), the real actuator
with the classical fit, and with each richer Bouc-Wen-family fit that the closed-loop plant
can host (``params.GeneralizedPlantParams``: exponent n, quadratic term d2), and, to attribute
the change, set 1 with the classical fit's alpha2 only, then with its alpha2, d_p and A (set 1's
B, Gamma kept), and the Prandtl-Ishlinskii fit as a plant with internal play states
(``drive_plants.PIPlantParams``: Y = w0 u + sum w_i z_i replaces d_p u - h, the plays virgin at
u = 0), and the creep and two-pole fits likewise (``drive_plants.CreepPlantParams``,
``TwoPolePlantParams``: q(0) = -h(0) as the classical rows' hysteresis, the extra linear
state in equilibrium; for two poles the object acts on the output pole tau2).

Loop: ``mode = "sampled"`` (clean digital controller, Ts = dt = 1 ms, rk4), the paper's
reference, disturbance and initial state, 10 s. Reported: max|e|, max|e| after 1 s, ISE, whether
|e| < l = 0.65 mN held (the barrier guarantee that the letter proves for plant = model), max|u|.

    python experiments/closed_loop_real_actuator.py --compare results/compare_piezo/compare.json \
        --out results/closed_loop_real_actuator
"""

import argparse
import dataclasses
import json
import pathlib
import warnings

import jax

jax.config.update("jax_enable_x64", True)
from piezojax._xla.flags import use_small_loops  # noqa: E402

use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (xla_flags)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from piezojax.config.simulation import load_config  # noqa: E402
from piezojax.io import prepare_output_dir, write_json, write_text  # noqa: E402
from piezojax.models.drive_plants import CreepPlantParams, PIPlantParams, TwoPolePlantParams  # noqa: E402
from piezojax.models.params import TABLE_I, GeneralizedPlantParams, PlantParams  # noqa: E402
from piezojax.plots.simulation import new_figure, save_figure  # noqa: E402
from piezojax.sim.diagnostics import SimulationDiverged  # noqa: E402
from piezojax.sim.metrics import trajectory_metrics  # noqa: E402
from piezojax.sim.run import simulate  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
#: The models of the comparison that the closed-loop plant can host, and how.
HOSTABLE = ("displacement", "displacement_gbw", "displacement_asym", "displacement_creep",
            "displacement_2pole", "prandtl_ishlinskii")  # fmt: skip


def drive_contact_plant(row: dict, h0: float, dtype=None):
    """The creep or two-pole fit (compare.json row) in contact with set 1's object
    (``drive_plants``): q(0) = -h(0) at u = 0 (the classical rows' initial hysteresis), the
    creep state at rest (0) or the drive's pole in equilibrium (q(0))."""
    p = row["params"]
    s1 = TABLE_I[1]
    values = dict(alpha1=1.0, alpha2=p["alpha2"], p=s1["p"], c_ob=s1["c_ob"], k_ob=s1["k_ob"],
                  k=p["k"], a=p["a"], g=p["g"], B=p["B"], x0=[-h0, 0.0])  # fmt: skip
    if row["model"] == "displacement_creep":
        values.update(kc=p["kc"], tau_c=p["tau_c"])
        return CreepPlantParams.create(dtype=dtype, **values), values
    # the drive's pole in equilibrium with its drive k u + q = q(0) at u = 0
    values.update(tau2=p["tau2"], x0=[-h0, -h0])
    return TwoPolePlantParams.create(dtype=dtype, **values), values


def any_contact_plant(row: dict, h0: float):
    if row["model"] == "prandtl_ishlinskii":
        return pi_contact_plant(row)
    if row["model"] in ("displacement_creep", "displacement_2pole"):
        return drive_contact_plant(row, h0)
    return contact_plant(row)


def pi_contact_plant(row: dict, dtype=None):
    """The Prandtl-Ishlinskii fit (compare.json row) in contact with set 1's object: weights
    w1..w_{N-1} on thresholds i r_max/N, the linear weight w0, eps and alpha2 from the fit."""
    p = row["params"]
    N = sum(1 for k in p if k.startswith("w") and k[1:].isdigit())
    s1 = TABLE_I[1]
    values = dict(alpha1=1.0, alpha2=p["alpha2"], p=s1["p"], c_ob=s1["c_ob"], k_ob=s1["k_ob"],
                  w0=p["w0"], weights=[p[f"w{i}"] for i in range(1, N)],
                  thresholds=[i * p["r_max"] / N for i in range(1, N)], eps=p["eps"])  # fmt: skip
    return PIPlantParams.create(dtype=dtype, **values), values


def contact_plant(row: dict, dtype=None):
    """The contact plant of SPEC §1 from a fitted displacement model (compare.json row)."""
    ph = row["physical"]
    s1 = TABLE_I[1]
    values = dict(alpha1=1.0, alpha2=ph["alpha2"], d_p=ph["d_p"], p=s1["p"], c_ob=s1["c_ob"],
                  k_ob=s1["k_ob"], A=ph["A"], B=ph["B"], Gamma=ph["Gamma"])  # fmt: skip
    if row["model"] == "displacement":
        return PlantParams.create(dtype=dtype, **values), values
    n = ph.get("n", 1.0)
    d2 = ph.get("k2", 0.0)
    return GeneralizedPlantParams.create(dtype=dtype, n=n, d2=d2, **values), dict(
        values, n=n, d2=d2
    )


def run(cfg, plant, settings, h0=None):
    params = dataclasses.replace(cfg.params, plant=plant)
    if h0 is not None:  # the initial hysteresis offset (sensitivity rows)
        cfg = dataclasses.replace(cfg, scenario=dataclasses.replace(
            cfg.scenario, h0=jnp.asarray(h0, jnp.result_type(cfg.scenario.h0))))  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            traj = simulate(params, cfg.scenario, settings)
        except SimulationDiverged as err:
            return None, dict(diverged=str(err)), [str(w.message) for w in caught]
    l = cfg.params.controller.l
    m = {k: np.asarray(v).item() for k, v in trajectory_metrics(traj, l).items()}
    m["max_abs_u"] = max(abs(m["u_min"]), abs(m["u_max"]))
    return traj, m, [str(w.message) for w in caught]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--compare", type=pathlib.Path,
                    default=ROOT / "results" / "compare_piezo" / "compare.json")  # fmt: skip
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args()
    if not args.compare.is_file():
        raise SystemExit(f"error: {args.compare} not found; run experiments/compare_piezo.py "
                         "first")  # fmt: skip
    summary = json.loads(args.compare.read_text())
    out = prepare_output_dir(args.out, force=args.force)
    cfg = load_config(ROOT / "configs" / "paper.toml")
    settings = cfg.settings.replace(mode="sampled", method="rk4")
    rows = [r for r in summary["rows"] if r["model"] in HOSTABLE]
    best_hostable = min(rows, key=lambda r: r["nrmse_test"])
    best_overall = min(summary["rows"], key=lambda r: r["nrmse_test"])
    plants = [("nominal set 1 (plant = model)", cfg.params.plant, TABLE_I[1], None)]
    classical = next((r for r in rows if r["model"] == "displacement"), None)
    if classical is not None:
        # attribution: set 1 with the real actuator's lag only, then also its gains d_p and A
        # (set 1's B, Gamma kept: how far the hysteresis saturates)
        ph = classical["physical"]
        steps = (("set 1, real α2", dict(alpha2=ph["alpha2"])),
                 ("set 1, real α2, d_p, A", dict(alpha2=ph["alpha2"], d_p=ph["d_p"], A=ph["A"])))  # fmt: skip
        for label, change in steps:
            values = dict(TABLE_I[1], **change)
            plants.append((label, PlantParams.create(**values), values, None))
    for r in rows:
        P, values = any_contact_plant(r, float(cfg.scenario.h0))
        plants.append((f"real actuator, {r['label']}", P, values, r))
    results, trajs = [], []
    # sensitivity to the initial hysteresis h(0) (the paper's 2 um, or a relaxed actuator, 0)
    for r in [r for r in rows if r["model"] in ("displacement", "prandtl_ishlinskii")]:
        P, values = any_contact_plant(r, 0.0)
        plants.append((f"real actuator, {r['label']}, h(0) = 0", P, dict(values, h0=0.0), r))
    for label, P, values, r in plants:
        traj, m, caught = run(cfg, P, settings, h0=values.get("h0"))
        results.append(dict(plant=label, model=r["model"] if r else "set 1",
                            nrmse_test=r["nrmse_test"] if r else None,
                            plant_params=values, metrics=m, warnings=caught))  # fmt: skip
        trajs.append((label, traj))
        print(label, {k: m.get(k) for k in ("max_abs_e", "max_abs_e_after_1s", "ise",
                                             "barrier_held", "max_abs_u")})  # fmt: skip

    l = float(cfg.params.controller.l)
    lines = ["| plant | held-out NRMSE of its fit | max abs e [mN] | max abs e after 1 s [mN] | "
             "ISE [mN²·s] | abs e < l = 0.65 held | max abs u [V] |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for res in results:
        m = res["metrics"]
        fit = "—" if res["nrmse_test"] is None else f"{res['nrmse_test']:.3%}"
        if "diverged" in m:
            lines.append(f"| {res['plant']} | {fit} | diverged | | | | |")
            continue
        held = (
            "yes"
            if m["barrier_held"]
            else f"**no** (first at t = {m['first_violation_time']:.3f} s)"
        )
        lines.append(f"| {res['plant']} | {fit} | {m['max_abs_e']:.4f} | "
                     f"{m['max_abs_e_after_1s']:.4f} | {m['ise']:.4g} | {held} | "
                     f"{m['max_abs_u']:.1f} |")  # fmt: skip
    table = "\n".join(lines) + "\n"
    print(table)
    note = (f"best held-out model overall: {best_overall['label']} ({best_overall['nrmse_test']:.3%}); "
            f"best the closed-loop plant can host: {best_hostable['label']} "
            f"({best_hostable['nrmse_test']:.3%})")  # fmt: skip
    print(note)
    write_json(out / "closed_loop_real_actuator.json", dict(
        results=results, settings=dict(mode=settings.mode, method=settings.method, dt=settings.dt,
                                       t_end=settings.t_end), l=l, compare=str(args.compare),
        best_overall=best_overall["label"], best_hostable=best_hostable["label"], note=note))  # fmt: skip
    write_text(out / "closed_loop_real_actuator.md", table + "\n" + note + "\n")

    fig, axes = new_figure(3, 1, sharex=True, figsize=(8.5, 8.0))
    colors = (
        "#222222",
        "#1f77b4",
        "#d62728",
        "#2ca02c",
        "#9467bd",
        "#ff7f0e",
        "#8c564b",
        "#e377c2",
    )
    t_ref = None
    for i, (label, traj) in enumerate(trajs):
        if traj is None:
            continue
        t = np.asarray(traj["t"])
        if t_ref is None:
            t_ref = t
            axes[0].plot(t, np.asarray(traj["f_ref"]), color="#888888", ls="--", lw=1.0,
                         label="reference $f^d$")  # fmt: skip
        c = colors[i % len(colors)]
        axes[0].plot(t, np.asarray(traj["f"]), color=c, lw=0.9, label=label)
        axes[1].plot(t, np.asarray(traj["e"]), color=c, lw=0.9)
        axes[2].plot(t, np.asarray(traj["u"]), color=c, lw=0.9)
    axes[1].axhline(l, color="#999999", ls=":", lw=1.0)
    axes[1].axhline(-l, color="#999999", ls=":", lw=1.0, label="barrier ±l")
    axes[0].set_ylabel("force f [mN]")
    axes[1].set_ylabel("error e [mN]")
    axes[2].set_ylabel("voltage u [V]")
    axes[2].set_xlabel("time [s]")
    axes[0].legend(fontsize=7, loc="best")
    axes[1].legend(fontsize=7, loc="best")
    axes[0].set_title("letter's controller (designed for set 1) on the fitted real actuator, "
                      "sampled loop", fontsize=9)  # fmt: skip
    save_figure(fig, out / "closed_loop_real_actuator.png")
    print(f"wrote closed_loop_real_actuator.json/.md/.png to {out}")


if __name__ == "__main__":
    main()
