"""Reproduce the letter's simulations (supplementary Figures 1-4 and 6-9) and its errata.

    python experiments/reproduce_paper.py --out DIR [--force]

Reads ``configs/`` and the published curves in ``../shared/data/published_curves`` (beside the
checkout; the overlays and deviations are skipped if it is absent), and writes into ``DIR``:
the figures as PNGs, ``results.json`` and ``results.md`` (printed at the end):

(a) the max abs deviation of the paper mode from every published curve, by sample index;
(b) iae, max|e| after 1 s, u range and peak |δ̂| of every figure's run, in the published loop
    (``paper`` mode) and in a clean digital loop (``sampled``, Ts = dt = 1 ms, same dopri5), and
    how the paper mode's numbers move as dt is halved;
(c) the errata demonstrations of SPEC §6: eq. (36) as printed, the published mis-wiring of the
    controller's "u" input against the voltage (isolated by a copy of the paper loop with that
    one wire changed, checked to reproduce ``simulate`` exactly with the published wire), Table I
    against the published file for sets 2 and 3, and B = Γ in the file's values.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time
import warnings

import jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
PUBLISHED = ROOT.parent / "shared" / "data" / "published_curves"


T0 = time.perf_counter()


def _log(msg: str) -> None:
    print(f"[{time.perf_counter() - T0:6.1f} s] {msg}", flush=True)


# --------------------------------------------------------------------------------------------
# Runs


def run_config(
    name: str, *, mode: str = "paper", dt: float | None = None, check: bool = True,
    wiring: str = "published",
):  # fmt: skip
    """Load ``configs/<name>.toml``, optionally switch to the sampled loop, change dt or (paper
    mode) wire the controller's "u" input to the voltage instead of the published h', simulate.

    Returns ``(config, signals as NumPy, trajectory, Lemma-5/observer warnings raised on load)``.
    """
    import numpy as np

    import piezojax as pj
    from piezojax.config.simulation import load_config

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cfg = load_config(CONFIGS / f"{name}.toml")
    st = cfg.settings
    if dt is not None:
        st = st.replace(dt=dt)
    if mode == "sampled":
        st = st.replace(mode="sampled", Ts=st.dt)
    st = st.replace(wiring=wiring)
    traj = pj.simulate(cfg.params, cfg.scenario, st, check=check)
    sig = {k: np.asarray(v) for k, v in traj.signals.items()}
    return cfg, sig, traj, [str(w.message) for w in caught]


# --------------------------------------------------------------------------------------------
# Comparison with the published curves

#: Published panel -> {published signal: our signal (name, or a function of the signals)}.
PANELS = {
    "fig1_panel1": {"f": "f", "fhat": "f_hat"},
    "fig1_panel2": {"h": "h", "hhat": "h_hat"},
    "fig2_panel1": {"f": "f", "fd": "f_ref", "delta": "delta"},
    "fig3_panel1": {"e": "e"},
    "fig3_panel2": {"e": "e"},
    "fig4_panel1": {"u": "u"},
    "fig4_panel2": {"delta": "delta", "dhat": "delta_hat"},
    "fig4_panel3": {"sigma1": "sigma1", "arg_sigma1": "sigma1_arg"},
    "fig4_panel4": {"sigma2": "sigma2", "arg_sigma2": "sigma2_arg"},
    "fig6_panel1": {
        "fhat_minus_f": ("f_hat", "f"),
        "hhat_minus_h": ("h_hat", "h"),
        "dhat_minus_delta": ("delta_hat", "delta"),
    },
    "fig6_panel2": {
        "fhat_minus_f": ("f_hat", "f"),
        "hhat_minus_h": ("h_hat", "h"),
        "dhat_minus_delta": ("delta_hat", "delta"),
    },
}


def load_published() -> dict | None:
    import numpy as np

    if not PUBLISHED.is_dir():
        return None
    return {p: dict(np.load(PUBLISHED / f"{p}.npz")) for p in PANELS}


def ours(sig, spec):
    return sig[spec[0]] - sig[spec[1]] if isinstance(spec, tuple) else sig[spec]


def deviations(sig, published) -> dict:
    """Max abs deviation per panel and signal, on the published points with idx >= 0."""
    import numpy as np

    out = {}
    for panel, mapping in PANELS.items():
        d = published[panel]
        for key, spec in mapping.items():
            idx, y = d[f"idx_{key}"], d[f"y_{key}"]
            ok = idx >= 0
            err = np.abs(ours(sig, spec)[idx[ok]] - y[ok])
            i = int(np.argmax(err))
            out[f"{panel}:{key}"] = dict(max_abs=float(err[i]), at_t=float(idx[ok][i]) * 1e-3,
                                         points=int(ok.sum()))  # fmt: skip
    return out


# --------------------------------------------------------------------------------------------
# Figures


def reproduction_figures(sig, published, out: pathlib.Path, l: float, M1: float, M2: float):
    """Supplementary Figures 1-4 and 6 with the published curves (thin, dashed) overlaid."""
    from piezojax.plots import simulation as plots

    pub = published or {}
    t = sig["t"]
    C = plots.COLORS

    def cv(y, label, key, color, **kw):
        return (t, y, label, key, dict(color=color, **kw))

    def ylim(panel):
        return tuple(pub[panel]["ylim"]) if panel in pub and "ylim" in pub[panel] else None

    paths = [
        plots.plot_panels([
            dict(curves=[cv(sig["f"], "$f$", "f", C["f"]), cv(sig["f_hat"], r"$\hat f$", "fhat",
                 C["f_hat"], lw=1.0)], published=pub.get("fig1_panel1"), ylabel="force [mN]",
                 title="force and its estimate"),
            dict(curves=[cv(sig["h"], "$h$", "h", C["h"]), cv(sig["h_hat"], r"$\hat h$", "hhat",
                 C["h_hat"], lw=1.0)], published=pub.get("fig1_panel2"),
                 ylabel="hysteresis [µm]", title="hysteresis and its estimate"),
        ], out / "fig1_force_hysteresis.png", title="Supplementary Fig. 1 (nominal run)"),
        plots.plot_panels([
            dict(curves=[cv(sig["f"], "$f$", "f", C["f"]), cv(sig["f_ref"], "$f^d$", "fd", C["f_ref"],
                 lw=1.0), cv(sig["delta"], r"$\delta$", "delta", C["delta"], lw=1.0)],
                 published=pub.get("fig2_panel1"), ylabel="mN  |  mN/s"),
        ], out / "fig2_force_reference_disturbance.png",
            title="Supplementary Fig. 2: force, reference and disturbance"),
        plots.plot_panels([
            dict(curves=[cv(sig["e"], "$e$", "e", C["e"])], published=pub.get("fig3_panel1"),
                 ylabel="error [mN]", bounds=[(l, f"±l = ±{l:g}")], title="0-10 s"),
            dict(curves=[cv(sig["e"], "$e$", "e", C["e"])], published=pub.get("fig3_panel2"),
                 ylabel="error [mN]", bounds=[(l, f"±l = ±{l:g}")], xlim=(0.0, 0.1),
                 title="0-0.1 s"),
        ], out / "fig3_tracking_error.png", ncols=2, sharex=False, figsize=(11, 4.2),
            title="Supplementary Fig. 3: tracking error"),
        plots.plot_panels([
            dict(curves=[cv(sig["u"], "$u$", "u", C["u"])], published=pub.get("fig4_panel1"),
                 ylabel="voltage [V]", title="voltage"),
            dict(curves=[cv(sig["delta"], r"$\delta$", "delta", C["delta"]),
                         cv(sig["delta_hat"], r"$\hat\delta$", "dhat", C["delta_hat"], lw=1.0)],
                 published=pub.get("fig4_panel2"), ylabel="disturbance [mN/s]",
                 title="disturbance and its estimate"),
            dict(curves=[cv(sig["sigma1_arg"], "argument", "arg_sigma1", C["arg"], lw=1.0),
                         cv(sig["sigma1"], "σ1", "sigma1", C["u"])],
                 published=pub.get("fig4_panel3"), ylabel="σ1 [mN/s]",
                 bounds=[(M1, f"±M1 = ±{M1:g}")], ylim=ylim("fig4_panel3"),
                 title=r"σ1 and its argument $-k_1 e (l^2 - e^2)$"),
            dict(curves=[cv(sig["sigma2_arg"], "argument", "arg_sigma2", C["arg"], lw=1.0),
                         cv(sig["sigma2"], "σ2", "sigma2", C["u"])],
                 published=pub.get("fig4_panel4"), ylabel="σ2 [mN/s]",
                 bounds=[(M2, f"±M2 = ±{M2:g}")], ylim=ylim("fig4_panel4"),
                 title=r"σ2 and its argument $-k_2 e / (l^2 - e^2)$"),
        ], out / "fig4_control_disturbance_saturations.png", ncols=2,
            title="Supplementary Fig. 4"),
    ]  # fmt: skip
    obs_curves = [
        cv(sig["f_hat"] - sig["f"], r"$\hat f - f$", "fhat_minus_f", C["f"]),
        cv(sig["h_hat"] - sig["h"], r"$\hat h - h$", "hhat_minus_h", C["h"]),
        cv(sig["delta_hat"] - sig["delta"], r"$\hat\delta - \delta$", "dhat_minus_delta",
           C["delta_hat"]),
    ]  # fmt: skip
    paths.append(
        plots.plot_panels(
            [
                dict(
                    curves=obs_curves,
                    published=pub.get("fig6_panel1"),
                    ylabel="error [mN | µm | mN/s]",
                    title="0-10 s",
                ),
                dict(
                    curves=obs_curves,
                    published=pub.get("fig6_panel2"),
                    ylabel="error [mN | µm | mN/s]",
                    xlim=(9.0, 10.0),
                    ylim=ylim("fig6_panel2"),
                    title="9-10 s",
                ),
            ],
            out / "fig6_observer_errors.png",
            sharex=False,
            title="Supplementary Fig. 6: observer errors (estimate − true)",
        )  # fmt: skip
    )
    return paths


# --------------------------------------------------------------------------------------------
# Tables


def metric_row(traj, l: float) -> dict:
    import numpy as np

    import piezojax as pj

    m = pj.trajectory_metrics(traj, l)
    keys = ("iae", "max_abs_e_after_1s", "u_min", "u_max", "peak_delta_hat", "barrier_held")
    return {k: np.asarray(m[k]).item() for k in keys}


def fmt(x, d=4) -> str:
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{d}g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.2e}"
    return str(x)


def markdown(res: dict) -> str:
    L = ["# Reproduction of Flores & Rakotondrabe (L-CSS 2023), supplementary simulations", ""]
    L += ["Units: mN, s, V. `paper` = the published Simulink loop (one-step memories, ±100 clips,",
          "controller \"u\" wired to the delayed plant h'); `sampled` = clean digital controller",
          "(Ts = dt = 1 ms, ZOH, voltage u, same dopri5). Run time "
          f"{res['runtime_s']:.0f} s.", ""]  # fmt: skip
    dev = res.get("published_deviation")
    L += ["## (a) Paper mode against the published curves (max abs deviation at sample points)", ""]
    if dev is None:
        L += ["Published curves not found; skipped.", ""]
    else:
        L += ["| panel:signal | max abs dev | at t [s] | points |", "|---|---|---|---|"]
        for k, v in dev.items():
            L.append(f"| {k} | {v['max_abs']:.2e} | {v['at_t']:.3f} | {v['points']} |")
        worst = max(v["max_abs"] for v in dev.values())
        L += ["", f"Worst over all panels: {worst:.2e}.", ""]
    L += ["## (b) Figures of merit", "",
          "| run | mode | iae [mN·s] | max abs e after 1 s [mN] | u min [V] | u max [V] | "
          "peak abs δ̂ [mN/s] | abs e < l always |",
          "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, modes in res["metrics"].items():
        for mode, m in modes.items():
            L.append(
                f"| {name} | {mode} | {fmt(m['iae'])} | {fmt(m['max_abs_e_after_1s'])} | "
                f"{fmt(m['u_min'])} | {fmt(m['u_max'])} | {fmt(m['peak_delta_hat'])} | "
                f"{fmt(m['barrier_held'])} |"
            )
    L += ["", "Nominal run, paper mode, as dt is halved (the published loop is a sampled-data "
          "system: its memories hold one step, so the result depends on dt):", "",
          "| dt [s] | iae | max abs e after 1 s | u min | u max | peak abs δ̂ | "
          "max abs Δf vs dt = 1e-3 |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for dt, m in res["dt_study"].items():
        L.append(
            f"| {dt} | {fmt(m['iae'], 6)} | {fmt(m['max_abs_e_after_1s'])} | {fmt(m['u_min'])} | "
            f"{fmt(m['u_max'])} | {fmt(m['peak_delta_hat'])} | {fmt(m['max_abs_df_vs_1ms'])} |"
        )
    er = res["errata"]
    e36 = er["eq36_printed"]
    L += ["", "## (c) Errata demonstrations (SPEC §6)", "",
          "**Eq. (36) as printed** (`configs/paper_eq36_printed.toml`: f̂ in e and in a1 f; "
          f"e(0) = f̂(0) − f^d(0) = {e36['e0']:g}, outside (−l, l)). SPEC §6.5: f(10) ≈ −100 mN, "
          "u(10) ≈ −363 V.", "",
          "| loop | non-finite | f(10) [mN] | u(10) [V] | max abs e after 1 s [mN] |",
          "|---|---|---|---|---|"]  # fmt: skip
    names = dict(paper="paper mode (published wire)", paper_voltage_wire="paper mode, voltage wire",
                 sampled="sampled mode (clean)")  # fmt: skip
    for k, label in names.items():
        v = e36[k]
        nf = "no" if v["nonfinite_step"] < 0 else f"from step {v['nonfinite_step']}"
        L.append(f"| {label} | {nf} | {v['f_10']:.2f} | {v['u_10']:.2f} | "
                 f"{v['max_abs_e_after_1s']:.3g} |")  # fmt: skip
    L.append("")
    w = er["wiring"]
    L += ["**The published mis-wiring** (controller's \"u\" input = delayed, clipped plant h' "
          "instead of the voltage u), isolated with `SimSettings(wiring=\"voltage\")`, which "
          "changes only that wire:", "",
          "| comparison | quantity | value | SPEC |", "|---|---|---|---|",
          f"| Fig. 2, paper mode: published wire vs voltage wire | max abs Δf [mN] | "
          f"{w['fig2_max_df_wire_only']:.4f} | 0.12 |",
          f"| Fig. 2: paper mode vs sampled mode (wire + loop breaking + clips) | max abs Δf "
          f"[mN] | {w['fig2_max_df_paper_vs_sampled']:.4f} | |",
          f"| Fig. 9, SMC+FF, ∫abs e over 10 s, published wire (paper mode) | mN·s | "
          f"{w['smc_iae_published']:.4f} | 0.90 |",
          f"| Fig. 9, SMC+FF, paper mode with the voltage wire | mN·s | "
          f"{w['smc_iae_voltage']:.4f} | 2.71 |",
          f"| Fig. 9, SMC+FF, sampled mode | mN·s | {w['smc_iae_sampled']:.4f} | |",
          ""]  # fmt: skip
    L += ["**Figure 7, Table I vs the published file** (sets 2 and 3, paper mode):", "",
          "| set | B (table/file) | Γ (table/file) | iae table | iae file | max abs Δf [mN] |",
          "|---|---|---|---|---|---|"]  # fmt: skip
    for s, v in er["table_vs_file"].items():
        L.append(
            f"| {s} | {v['B_table']:g} / {v['B_file']:g} | {v['Gamma_table']:g} / "
            f"{v['Gamma_file']:g} | {v['iae_table']:.6f} | {v['iae_file']:.6f} | "
            f"{v['max_abs_df']:.2e} |"
        )
    L += ["", "**B = Γ in the file's values** (Lemma 5 needs B > abs Γ): warnings raised when "
          "loading the Figure 7 configs:", ""]  # fmt: skip
    for s, msgs in er["lemma5_warnings"].items():
        L.append(f"- {s}: " + ("; ".join(msgs) if msgs else "none"))
    L += ["", "## Figures", ""] + [f"- `{p}`" for p in res["figures"]] + [""]
    return "\n".join(L)


# --------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=pathlib.Path, help="output directory")
    ap.add_argument("--force", action="store_true", help="empty DIR first if it exists")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from piezojax._xla.flags import use_small_loops

    use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (xla_flags)

    import numpy as np

    from piezojax import io
    from piezojax.plots import simulation as plots

    t_start = time.perf_counter()
    out = io.prepare_output_dir(args.out, args.force)
    published = load_published()
    res: dict = dict(metrics={}, errata={}, figures=[])
    figs: list[pathlib.Path] = []

    # Nominal run (Figures 1-4, 6).
    _log("nominal run, paper mode")
    cfg, nom, traj, _ = run_config("paper")
    g = cfg.params.controller
    l, M1, M2 = float(g.l), float(g.M1), float(g.M2)
    res["published_deviation"] = deviations(nom, published) if published else None
    figs += reproduction_figures(nom, published, out, l, M1, M2)
    figs.append(plots.plot_hysteresis_loop(nom, out / "hysteresis_loop.png", title="nominal"))
    _, nom_s, traj_s, _ = run_config("paper", mode="sampled")
    res["metrics"]["nominal (Figs. 1-6)"] = dict(paper=metric_row(traj, l),
                                                 sampled=metric_row(traj_s, l))  # fmt: skip

    # dt study.
    _log("nominal run, dt = 5e-4 and 2.5e-4")
    res["dt_study"] = {}
    for dt in (1e-3, 5e-4, 2.5e-4):
        _, s, tr, _ = run_config("paper", dt=dt) if dt != 1e-3 else (None, nom, traj, None)
        k = int(round(1e-3 / dt))
        row = metric_row(tr, l)
        row["max_abs_df_vs_1ms"] = float(np.max(np.abs(s["f"][::k] - nom["f"])))
        res["dt_study"][f"{dt:g}"] = row

    # Figure 7: four parameter sets (published file values).
    _log("Figure 7: parameter sets 1-4")
    sets, warn7 = {}, {}
    for n in (1, 2, 3, 4):
        _, s, tr, caught = run_config(f"fig7_set{n}")
        _, _, tr_s, _ = run_config(f"fig7_set{n}", mode="sampled")
        sets[f"set {n}"] = s
        warn7[f"set {n} (file)"] = [m for m in caught if "Lemma 5" in m]
        res["metrics"][f"Fig. 7, set {n}"] = dict(paper=metric_row(tr, l),
                                                  sampled=metric_row(tr_s, l))  # fmt: skip
    figs.append(plots.plot_comparison(
        sets, out / "fig7_parameter_sets.png",
        rows=[("f", "force [mN]"), ("e", "error [mN]"), ("e", "error, first 1 s [mN]")],
        xlims=[None, None, (0.0, 1.0)], reference="f_ref", bounds={"e": l},
        title="Supplementary Fig. 7: parameter sets of Table I (published file values)",
    ))  # fmt: skip

    # Table vs file for sets 2, 3 (same config, plant.source = "table").
    _log("Figure 7: sets 2 and 3 with Table I's printed values")
    import piezojax as pj

    res["errata"]["table_vs_file"] = {}
    for n in (2, 3):
        cfg_f, s_f, tr_f, _ = run_config(f"fig7_set{n}")
        Pt, Pf = pj.parameter_set(n, "table"), pj.parameter_set(n, "file")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            p_t = pj.LoopParams.create(Pt, cfg_f.params.observer, cfg_f.params.controller)
        tr_t = pj.simulate(p_t, cfg_f.scenario, cfg_f.settings)
        s_t = {k: np.asarray(v) for k, v in tr_t.signals.items()}
        res["errata"]["table_vs_file"][f"set {n}"] = dict(
            B_table=float(Pt.B), B_file=float(Pf.B), Gamma_table=float(Pt.Gamma),
            Gamma_file=float(Pf.Gamma), iae_table=metric_row(tr_t, l)["iae"],
            iae_file=metric_row(tr_f, l)["iae"],
            max_abs_df=float(np.max(np.abs(s_t["f"] - s_f["f"]))),
        )  # fmt: skip
    res["errata"]["lemma5_warnings"] = warn7

    # Figures 8-9: G = 3, three laws.
    _log("Figures 8-9: G = 3, proposed law vs PI+FF vs SMC+FF")
    laws = {"proposed (BLF)": "fig8_blf", "PI+FF": "fig8_pi_ff", "SMC+FF": "fig8_smc_ff"}
    g3, g3_cfg = {}, {}
    for label, name in laws.items():
        c, s, tr, _ = run_config(name)
        _, s_s, tr_s, _ = run_config(name, mode="sampled")
        g3[label], g3_cfg[label] = s, c
        res["metrics"][f"Figs. 8-9, {label}"] = dict(paper=metric_row(tr, l),
                                                     sampled=metric_row(tr_s, l))  # fmt: skip
        if label == "SMC+FF":
            smc_sampled = s_s
    figs.append(plots.plot_comparison(
        g3, out / "fig8_abs_error_G3.png", rows=[("abs_e", "|e| [mN]")], bounds={"abs_e": l},
        title="Supplementary Fig. 8: tracking error norm, disturbance G = 3",
    ))  # fmt: skip
    figs.append(plots.plot_comparison(
        g3, out / "fig9_integral_abs_error_G3.png", rows=[("int_abs_e", "∫|e| dt [mN·s]")],
        title="Supplementary Fig. 9: integral of the error norm, disturbance G = 3",
    ))  # fmt: skip
    figs.append(plots.plot_comparison(
        g3, out / "fig8_forces_G3.png", rows=[("f", "force [mN]"), ("u", "voltage [V]")],
        reference="f_ref", title="G = 3: force and voltage of the three laws",
    ))  # fmt: skip

    # Errata: eq. (36) as printed, in the published loop, with the voltage wire, and sampled.
    _log("errata: eq. (36) as printed")
    c36, s36, tr36, _ = run_config("paper_eq36_printed", check=False)
    _, s36_s, tr36_s, _ = run_config("paper_eq36_printed", mode="sampled", check=False)
    _, s36_v, tr36_v, _ = run_config("paper_eq36_printed", wiring="voltage", check=False)
    e0 = float(c36.scenario.f_hat0) - float(c36.scenario.reference.value(0.0))
    e36 = dict(e0=e0)
    for key, s_, bad in (
        ("paper", s36, int(np.asarray(tr36.nonfinite_step))),
        ("paper_voltage_wire", s36_v, int(np.asarray(tr36_v.nonfinite_step))),
        ("sampled", s36_s, int(np.asarray(tr36_s.nonfinite_step))),
    ):
        late = np.abs(s_["e"][s_["t"] >= 1.0])
        e36[key] = dict(nonfinite_step=bad, f_10=float(s_["f"][-1]), u_10=float(s_["u"][-1]),
                        max_abs_e_after_1s=float(np.nanmax(late)))  # fmt: skip
    res["errata"]["eq36_printed"] = e36
    figs.append(plots.plot_comparison(
        {"eq. (36) as printed, paper mode": s36, "eq. (36) as printed, sampled mode": s36_s,
         "files (measured f), paper mode": nom},
        out / "erratum_eq36_printed.png",
        rows=[("f", "force [mN]"), ("u", "voltage [V]")], reference="f_ref",
        title="Erratum 6.5: eq. (36) as printed diverges",
    ))  # fmt: skip

    # Errata: the published wiring vs the voltage.
    _log("errata: published wiring vs the voltage u")
    _, nom_v, _, _ = run_config("paper", wiring="voltage")
    _, smc_v, _, _ = run_config("fig8_smc_ff", wiring="voltage")
    iae = lambda s: float(plots.derived_signal(s, "int_abs_e")[-1])  # noqa: E731
    res["errata"]["wiring"] = dict(
        fig2_max_df_wire_only=float(np.max(np.abs(nom_v["f"] - nom["f"]))),
        fig2_max_df_paper_vs_sampled=float(np.max(np.abs(nom_s["f"] - nom["f"]))),
        smc_iae_published=iae(g3["SMC+FF"]),
        smc_iae_voltage=iae({"t": smc_v["t"], "e": smc_v["e"]}),
        smc_iae_sampled=iae(smc_sampled),
    )  # fmt: skip
    figs.append(plots.plot_comparison(
        {"published wire (h')": nom, "voltage wire (u)": nom_v, "sampled mode": nom_s},
        out / "erratum_wiring_fig2.png", rows=[("f", "force [mN]"), ("e", "error [mN]")],
        reference="f_ref", title="Erratum 6.12: controller input 'u' wired to h' vs to u",
    ))  # fmt: skip

    res["figures"] = [p.name for p in figs]
    res["runtime_s"] = time.perf_counter() - t_start
    io.write_json(out / "results.json", res)
    md = markdown(res)
    io.write_text(out / "results.md", md)
    _log(f"wrote {len(figs)} figures, results.json and results.md into {out}")
    print()
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
