"""``piezojax sweep`` and ``piezojax attack`` (registered into ``piezojax.cli``'s subcommands).

``sweep CONFIG.toml --out DIR [--force] [--limit N] [--no-progress] [--distributed ...]``
    A Monte Carlo / grid sweep (``piezojax.studies.sweep``): writes ``DIR/sweep.csv`` (one row
    per scenario: index, grid cell and draw, grid values, the drawn plant and disturbance gain,
    every metric and design condition), ``DIR/summary.json`` (overall and per-cell probability
    that |e| < l held, quantiles, failing scenarios, throughput), ``DIR/config.toml`` (the input,
    verbatim) and figures (``p_barrier.png``, ``histograms.png``, ``worst.png``).

``attack CONFIG.toml --out DIR [--force]``
    Worst-case disturbance search (``piezojax.studies.attack``): writes ``DIR/attack.json``,
    ``DIR/worst_disturbance.csv`` (the worst trajectory), ``DIR/config.toml`` and figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys

import jax
import numpy as np

from piezojax import __version__
from piezojax.cli.common import (
    CONFIG,
    EXIT_OK,
    FORCE,
    NO_FIGURES,
    NO_PROGRESS,
    OUT,
    arg,
    config_folder,
    copy_config,
    output_dir,
    read_raw,
    subcommand,
    timings,
)
from piezojax.config.common import ConfigError
from piezojax.io import write_csv, write_json

LIMIT = arg("--limit", type=int, default=None, metavar="N",
            help="evaluate only the first N scenarios (a quick look at a large sweep)")  # fmt: skip
DISTRIBUTED = arg("--distributed", action="store_true",
                  help="call jax.distributed.initialize() first (run the same command on every "
                  "host; Slurm/Open MPI/TPU are detected, else give --coordinator, "
                  "--num-processes and --process-id); process 0 writes the files")  # fmt: skip
COORDINATOR = arg("--coordinator", default=None, metavar="HOST:PORT",
                  help="with --distributed: the coordinator's address (process 0's host)")  # fmt: skip
NUM_PROCESSES = arg("--num-processes", type=int, default=None, metavar="N",
                    help="with --distributed: number of processes (hosts)")  # fmt: skip
PROCESS_ID = arg("--process-id", type=int, default=None, metavar="I",
                 help="with --distributed: this process's index, 0..N-1")  # fmt: skip


def _initialize_distributed(args: argparse.Namespace) -> None:
    """``jax.distributed.initialize`` from the command line. It must come before anything
    starts JAX's backend (creating an array does, so parsing the configuration does), hence
    it is the subcommand's first call. On CPU the processes exchange results through JAX's
    CPU collectives, gloo unless another implementation is configured (without one, a CPU
    computation across processes cannot run)."""
    if not args.distributed:
        if any(x is not None for x in (args.coordinator, args.num_processes, args.process_id)):
            raise ConfigError("--coordinator/--num-processes/--process-id need --distributed")
        return
    n, i = args.num_processes, args.process_id
    if n is not None and n < 1:
        raise ConfigError(f"--num-processes must be >= 1, got {n}")
    if i is not None and not (i >= 0 and (n is None or i < n)):
        raise ConfigError(f"--process-id must be in 0..{'N-1' if n is None else n - 1}, got {i}")
    if jax.config.jax_cpu_collectives_implementation is None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kw = {k: v for k, v in (("coordinator_address", args.coordinator),
                            ("num_processes", n), ("process_id", i)) if v is not None}  # fmt: skip
    try:
        jax.distributed.initialize(**kw)
    except (RuntimeError, ValueError) as err:  # no coordinator, a timeout, missing arguments
        raise ConfigError(
            f"jax.distributed.initialize failed ({' '.join(str(err).split())[:300]}); check "
            "--coordinator HOST:PORT (process 0's host), --num-processes and --process-id"
        ) from None


@subcommand("sweep", "Monte Carlo / grid robustness sweep from a TOML config", CONFIG, OUT,
            FORCE, LIMIT, NO_PROGRESS, NO_FIGURES, DISTRIBUTED, COORDINATOR, NUM_PROCESSES,
            PROCESS_ID)  # fmt: skip
def run_sweep_command(args: argparse.Namespace) -> int:
    """Run the sweep described by CONFIG.toml (a simulate config plus a [sweep] section) and
    write into DIR: sweep.csv (one row per scenario), summary.json (probability that |e| < l
    held, quantiles of max|e| and iae, failing scenarios, throughput), config.toml (verbatim)
    and PNG figures (probability map, histograms, worst trajectories)."""
    from piezojax.config.sweep import parse_sweep_config
    from piezojax.studies.sweep import run_sweep, summarize

    clock = timings(args)
    _initialize_distributed(args)  # first: parsing the config starts JAX's backend
    with clock.phase("parse"):
        raw, source = read_raw(args.config)
        config, spec = parse_sweep_config(raw, config_folder(args.config))
        if args.limit is not None and args.limit < 1:
            raise ConfigError(f"--limit must be >= 1, got {args.limit}")
        writer = jax.process_index() == 0
        staged = output_dir(args, args.config) if writer else None
    s = config.settings
    progress = not args.no_progress and sys.stderr.isatty()
    with clock.phase("compute"):
        result = run_sweep(spec, config.params, config.scenario, s, progress=progress,
                           limit=args.limit)  # fmt: skip
    if not writer:  # every process computed its shards; process 0 gathered and writes
        return EXIT_OK
    summary = summarize(result)
    summary["run"].update(n_processes=jax.process_count(), config=str(args.config), mode=s.mode, method=s.method, dt=s.dt,
                          dtype=config.dtype, piezojax_version=__version__,
                          jax_version=jax.__version__)  # fmt: skip
    if config.fits:  # the fit files of [plant]/[model] fit: path, sha256, model, gauges
        summary["run"]["fits"] = config.fits
    out = staged.path
    with clock.phase("write"):
        cols = {k: np.asarray(v, dtype=float) for k, v in result.columns.items()}
        write_csv(out / "sweep.csv", cols, precision=12)
        copy_config(out, source)
    figures = [] if args.no_figures else ["p_barrier.png", "histograms.png", "worst.png"]
    if figures:
        _sweep_figures(args, config, spec, result, out, clock)
    write_json(out / "summary.json", dict(summary, run=clock.record(summary["run"])))
    out = staged.commit()

    o, run = summary["overall"], summary["run"]
    lo, hi = o["p_barrier_held_95ci"]
    print(f"swept {run['n_scenarios']} scenarios ({run['n_cells']} cell(s) x {spec.draws} "
          f"draws) of {s.t_end:g} s on {run['n_devices']} device(s) in "
          f"{run['wall_time_s']:.2f} s (+{run['compile_time_s']:.1f} s compile): "
          f"{run['scenario_seconds_per_second']:.4g} scenario-s/s")  # fmt: skip
    print(f"  P(|e| < l held) = {o['p_barrier_held']:.4f} (95% CI {lo:.4f}-{hi:.4f}), "
          f"max|e| median {o['max_abs_e']['q50']:.4g}, q99 {o['max_abs_e']['q99']:.4g}, "
          f"max {o['max_abs_e']['max']:.4g} mN; {o['n_nonfinite']} non-finite")  # fmt: skip
    print(f"  wrote sweep.csv, summary.json, config.toml and {len(figures)} figures to {out}")
    return EXIT_OK


def _sweep_figures(args, config, spec, result, out, clock) -> None:
    """The probability map, the histograms and the four worst scenarios' trajectories
    (simulated again from their indices: ``compute``)."""
    from piezojax.studies.sweep import probability_map, replay

    s = config.settings
    l = float(config.params.controller.l)
    with clock.phase("compute"):
        worst = np.argsort(-np.nan_to_num(result.columns["max_abs_e"], nan=np.inf))[:4]
        sig = replay(spec, config.params, config.scenario, s, worst)
        trajs = [(f"#{int(i)}: max|e| = {result.columns['max_abs_e'][i]:.3g}",
                  {k: v[j] for k, v in sig.items()}) for j, i in enumerate(worst)]  # fmt: skip
    with clock.phase("figures"):
        from piezojax.plots import sweep as sweep_plots

        sweep_plots.plot_probability_map(probability_map(result), spec.axes,
                                         out / "p_barrier.png",
                                         title=f"{pathlib.Path(args.config).stem}: "
                                         f"P(|e| < l held), {spec.draws} draws per cell")  # fmt: skip
        sweep_plots.plot_histograms(result.columns, l, out / "histograms.png")
        sweep_plots.plot_worst_trajectories(trajs, l, out / "worst.png")


def _attack_line(r: dict, method: str) -> str:
    verdict = "BROKEN" if r["broken"] else "held"
    return (f"  {method:>6}: bound {r['bound']:.4g} mN/s (rate {r['rate_bound']:.4g} mN/s^2): "
            f"best max|e|/l = {r['best_ratio']:.4g} -> {verdict} ({r['simulations']} sims, "
            f"{r['wall_time_s']:.1f} s)")  # fmt: skip


@subcommand("attack", "worst-case disturbance search by gradient ascent, with bisection on the "
            "bound and a random-search comparison", CONFIG, OUT, FORCE, NO_PROGRESS,
            NO_FIGURES)  # fmt: skip
def run_attack_command(args: argparse.Namespace) -> int:
    """Search the disturbance (a bounded piecewise-linear spline) that maximises a smooth maximum
    of |e|/l through the closed loop of CONFIG.toml (a simulate config plus an [attack] section),
    bisect on the bound for the smallest one that breaks |e| < l, compare with the best of as many
    random disturbances, and write into DIR: attack.json, worst_disturbance.csv (the worst
    trajectory found), config.toml (verbatim) and PNG figures."""
    from piezojax.config.attack import parse_attack_config
    from piezojax.studies.attack import (
        bisect,
        gradient_attack,
        n_knots,
        random_search,
        simulate_knots,
        without_attacker,
    )

    clock = timings(args)
    with clock.phase("parse"):
        raw, source = read_raw(args.config)
        config, spec, do_random = parse_attack_config(raw, config_folder(args.config))
        staged = output_dir(args, args.config)
    p, sc, s = config.params, config.scenario, config.settings
    budget = spec.starts * spec.iterations

    def log(method):
        return lambda r: print(_attack_line(r, method), flush=True)

    print(f"attack on {args.config}: {spec.starts} starts x {spec.iterations} iterations per "
          f"bound, t_end = {s.t_end:g} s, knots every {spec.spacing:g} s")  # fmt: skip
    grad = config.gradient
    with clock.phase("compute"):
        base = without_attacker(p, sc, s, spec)
        res_r = None
        if base["broken"]:  # D = 0 already breaks: the smallest breaking bound is 0, no search
            print(f"  the loop leaves |e| < l with no attacker (delta = 0): max|e|/l = "
                  f"{base['ratio']:.4g}, first at t = {base['first_violation_time']:.4g} s, so "
                  "the smallest bound that breaks it is 0; no search run (worst.png shows this "
                  "loop)", flush=True)  # fmt: skip
            zero = dict(bound=0.0, rate_bound=0.0, best_ratio=base["ratio"], simulations=1,
                        best_knots=np.zeros(n_knots(s.t_end, spec.spacing)))  # fmt: skip
            res_a = dict(threshold=0.0, held_below=None, history=[], at_threshold=zero)
            if do_random:
                res_r = dict(res_a)
        else:
            res_a = bisect(lambda b: gradient_attack(p, sc, s, spec, b, gradient=grad), spec,
                           log("attack"))  # fmt: skip
            if do_random:
                res_r = bisect(lambda b: random_search(p, sc, s, spec, b, budget), spec,
                               log("random"))  # fmt: skip

    out = staged.path
    l = float(p.controller.l)

    def strip(res):
        if res is None:
            return None
        hist = [{k: v for k, v in r.items() if k != "best_knots"} for r in res["history"]]
        return dict(threshold=res["threshold"], held_below=res["held_below"], history=hist,
                    simulations=int(sum(r["simulations"] for r in res["history"])))  # fmt: skip

    summary = dict(
        without_attacker=dict(max_abs_e_over_l=base["ratio"], broken=base["broken"],
                      first_violation_time=base["first_violation_time"]),  # fmt: skip
        attack=strip(res_a), random_search=strip(res_r),
        spec=dataclasses.asdict(spec),
        run=dict(config=str(args.config), t_end=s.t_end, dt=s.dt, mode=s.mode, method=s.method,
                 dtype=config.dtype, l=l, random_budget_per_bound=budget,
                 piezojax_version=__version__, jax_version=jax.__version__),
    )  # fmt: skip
    if config.fits:  # the fit files of [plant]/[model] fit: path, sha256, model, gauges
        summary["run"]["fits"] = config.fits
    files = ["attack.json", "config.toml", "worst_disturbance.csv"]
    worst = res_a["at_threshold"] or max(res_a["history"], key=lambda r: r["best_ratio"])
    with clock.phase("compute"):
        tr = simulate_knots(p, sc, s, spec, worst["best_knots"])
        sig = {k: np.asarray(v) for k, v in tr.signals.items()}
    with clock.phase("write"):
        write_csv(out / "worst_disturbance.csv", sig)
        copy_config(out, source)
    summary["worst"] = dict(bound=worst["bound"], best_ratio=worst["best_ratio"],
                            knots=worst["best_knots"].tolist(), spacing=spec.spacing)  # fmt: skip
    if not args.no_figures:
        with clock.phase("figures"):
            from piezojax.plots import sweep as sweep_plots

            title = "no attacker (δ = 0): the loop already leaves |e| < l" if base["broken"] else ""
            sweep_plots.plot_attack(sig, l, worst["bound"], worst["rate_bound"],
                                    out / "worst.png", title)  # fmt: skip
            files.append("worst.png")
            hist = [dict(r, method="attack") for r in res_a["history"]]
            if res_r is not None:
                hist += [dict(r, method="random") for r in res_r["history"]]
            if hist:  # none when the undisturbed loop already breaks the barrier
                sweep_plots.plot_bisection(hist, out / "bisection.png")
                files.append("bisection.png")
    summary["run"] = clock.record(summary["run"])
    write_json(out / "attack.json", summary)
    out = staged.commit()
    print(f"  smallest bound that breaks |e| < l: attack {res_a['threshold']:.4g} mN/s"
          + ("" if res_r is None else f", random search {res_r['threshold']:.4g} mN/s")
          + f"; wrote {', '.join(files)} to {out}")  # fmt: skip
    return EXIT_OK
