"""``piezojax simulate CONFIG.toml --out DIR [--force]``: one closed-loop run. Writes
``DIR/trajectory.csv`` (every signal of ``SIGNAL_NAMES``, t first), ``DIR/metrics.json``
(``trajectory_metrics`` plus a ``run`` block), ``DIR/config.toml`` (the input file, verbatim) and
the figures of ``piezojax.plots.simulation.plot_simulation``."""

from __future__ import annotations

import argparse
import pathlib
import time
from typing import Any

import jax
import numpy as np

from piezojax import __version__
from piezojax.cli.common import (
    CONFIG,
    EXIT_OK,
    FORCE,
    NO_FIGURES,
    OUT,
    load,
    output_dir,
    subcommand,
    timings,
)
from piezojax.io import write_bytes, write_csv, write_json
from piezojax.plots import helper as figure_helper
from piezojax.sim.metrics import trajectory_metrics
from piezojax.sim.run import simulate
from piezojax.sim.settings import SIGNAL_NAMES

#: The figures the helper process draws (piezojax.plots.helper): about half of the drawing time,
#: so that with trajectory.csv written here both processes finish together.
PLOTS = "piezojax.plots.simulation"
HELPER_SHARE = ("error.png", "observer_errors.png", "hysteresis_loop.png")


def _scalar(x) -> Any:
    return np.asarray(x).item()


# --------------------------------------------------------------------------------------------
# Subcommands


@subcommand("simulate", "simulate one closed-loop run from a TOML config", CONFIG, OUT, FORCE,
            NO_FIGURES)  # fmt: skip
def run_simulate(args: argparse.Namespace) -> int:
    """Simulate the closed loop described by CONFIG.toml and write into DIR: trajectory.csv
    (every signal, t first), metrics.json (figures of merit and a run block), config.toml (a
    verbatim copy of the input) and PNG figures."""
    clock = timings(args)
    # the helper that draws part of the figures starts now, to be warm when they are drawn
    helper = None if args.no_figures else figure_helper.start()
    try:
        return _simulate(args, clock, helper)
    finally:
        if helper is not None:
            helper.close()


def _simulate(args: argparse.Namespace, clock, helper) -> int:
    with clock.phase("parse"):
        config, source = load(args.config)  # source: copied verbatim into DIR/config.toml
        staged = output_dir(args, args.config)
    s = config.settings
    with clock.phase("compute"):
        start = time.perf_counter()
        traj = simulate(config.params, config.scenario, s, gradient=config.gradient)
        signals = {k: np.asarray(traj.signals[k]) for k in SIGNAL_NAMES if k in traj.signals}
        wall = time.perf_counter() - start
        ctl = config.params.controller
        # one program instead of a dozen eager operations (each compiled on its own)
        metrics = jax.jit(trajectory_metrics)(traj, ctl.l)
        metrics = {k: _scalar(v) for k, v in metrics.items()}

    out = staged.path
    figure_args = dict(
        l=float(ctl.l), M1=float(ctl.M1), M2=float(ctl.M2),
        title=f"{pathlib.Path(args.config).stem}: {ctl.kind}, {s.mode} mode, {s.method}, "
        f"dt = {s.dt:g} s",
    )  # fmt: skip
    share = None
    if helper is not None:  # drawn there while this process writes and draws the others
        share = helper.submit(PLOTS, "plot_simulation", signals=signals, out_dir=str(out),
                              only=HELPER_SHARE, **figure_args)  # fmt: skip
    with clock.phase("write"):
        write_csv(out / "trajectory.csv", signals)
        write_bytes(out / "config.toml", source)
    figures = []
    if not args.no_figures:
        with clock.phase("figures"):
            # matplotlib is imported only by the subcommands that draw
            from piezojax.plots import simulation as plots

            if share is None:
                figures = plots.plot_simulation(signals, out, **figure_args)
            else:
                mine = [n for n in plots.SIMULATION_FIGURES if n not in HELPER_SHARE]
                figures = plots.plot_simulation(signals, out, **figure_args, only=mine)
                theirs = share.result()  # None: the helper failed, so they are drawn here
                if theirs is None:
                    theirs = plots.plot_simulation(signals, out, **figure_args, only=HELPER_SHARE)
                order = {n: i for i, n in enumerate(plots.SIMULATION_FIGURES)}
                figures = sorted([*figures, *map(pathlib.Path, theirs)],
                                 key=lambda f: order[f.name])  # fmt: skip
    run = dict(
        command="simulate", config=str(args.config), mode=s.mode, method=s.method, dt=s.dt,
        Ts=s.period, t_end=s.t_end, dtype=config.dtype, controller=ctl.kind,
        feedback=ctl.feedback, n_samples=int(signals["t"].size), wall_time_s=wall,
        piezojax_version=__version__, jax_version=jax.__version__,
    )  # fmt: skip
    if config.fits:  # the fit files of [plant]/[model] fit: path, sha256, model, gauges
        run["fits"] = config.fits
    write_json(out / "metrics.json", dict(metrics, run=clock.record(run)))
    out = staged.commit()

    held = "yes" if metrics["barrier_held"] else (
        f"no (|e| >= l = {float(ctl.l):g} first at t = {metrics['first_violation_time']:.4g} s)"
    )  # fmt: skip
    after = metrics["max_abs_e_after_1s"]
    after = f"{after:.6g} mN" if np.isfinite(after) else f"n/a (t_end = {s.t_end:g} s < 1 s)"
    print(f"simulated {s.t_end:g} s of {args.config} ({s.mode} mode, {s.method}, dt = {s.dt:g} s) "
          f"in {wall:.2f} s")  # fmt: skip
    print(f"  iae = {metrics['iae']:.6g} mN*s, max|e| after 1 s = {after}, barrier held: {held}")
    print(f"  wrote trajectory.csv, metrics.json, config.toml and {len(figures)} figure(s) "
          f"to {out}")  # fmt: skip
    return EXIT_OK
