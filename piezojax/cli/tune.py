"""``piezojax tune`` (registered into ``piezojax.cli``'s subcommands).

``tune CONFIG.toml --out DIR [--force] [--no-progress]``
    Gradient tuning of controller and observer gains (``piezojax.studies.tune``): writes
    ``DIR/tuned.toml`` (a complete simulate configuration with the tuned gains:
    ``piezojax simulate DIR/tuned.toml`` runs it), ``DIR/tune.json`` (history, initial and
    final gains, training/validation/test metrics before and after, simulation counts, wall
    time), ``DIR/config.toml`` (the input, verbatim) and figures ``learning_curve.png``,
    ``test_distributions.png`` and ``trajectory.png``.
"""

from __future__ import annotations

import argparse
import sys
import time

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
    config_folder,
    copy_config,
    output_dir,
    read_raw,
    subcommand,
    timings,
    warn,
)
from piezojax.io import write_json, write_text


def tuned_toml(raw: dict, result, base=None) -> str:
    """``DIR/tuned.toml``'s text, checked to parse back into a valid simulate configuration
    (relative ``fit`` paths made absolute from ``base``, the input configuration's folder)."""
    import tomllib

    import tomli_w

    from piezojax.config.simulation import parse_config
    from piezojax.config.tune import tuned_config

    cfg = tuned_config(raw, result.params_tuned, result.gains_tuned, base)
    text = "# Written by piezojax tune: the input configuration with the tuned gains.\n"
    text += tomli_w.dumps(cfg)
    parse_config(tomllib.loads(text))  # never write a file that `simulate` would refuse
    return text


@subcommand("tune", "tune controller and observer gains by gradient descent", CONFIG, OUT,
            FORCE, NO_PROGRESS, NO_FIGURES)  # fmt: skip
def run_tune_command(args: argparse.Namespace) -> int:
    """Tune the gains named in the [tune] section of CONFIG.toml (a simulate config plus
    [tune]) over its training scenarios and write into DIR: tuned.toml (a simulate config with
    the tuned gains), tune.json (history, gains, metrics of the training, validation and test
    sets before and after), config.toml (verbatim) and PNG figures (learning curve, test-set
    distributions, one trajectory before/after)."""
    from piezojax.config.tune import parse_tune_config
    from piezojax.studies.objective import REPORTED
    from piezojax.studies.tune import SET_TAGS, draw_set, trajectory, tune

    clock = timings(args)
    with clock.phase("parse"):
        raw, source = read_raw(args.config)
        base = config_folder(args.config)  # relative fit paths start here
        config, spec, _ = parse_tune_config(raw, base)
        staged = output_dir(args, args.config)
    s = config.settings
    progress = not args.no_progress and sys.stderr.isatty()
    t0 = time.perf_counter()
    with clock.phase("compute"):
        sets = {k: draw_set(spec, k, config.params, config.scenario, s.t_end) for k in SET_TAGS}
        result = tune(spec, config.params, config.scenario, s, progress=progress, log=warn,
                      sets=sets, gradient=config.gradient)  # fmt: skip
    with clock.phase("parse"):  # checks that the tuned.toml parses back
        text = tuned_toml(raw, result, base)
    out = staged.path
    l = float(config.params.controller.l)
    test = result.metrics["test"]
    report = dict(
        run=dict(config=str(args.config), piezojax_version=__version__, jax_version=jax.__version__,
                 mode=s.mode, method=s.method, dt=s.dt, Ts=s.period, t_end=s.t_end,
                 dtype=config.dtype, wall_time_s=time.perf_counter() - t0,
                 devices=[str(d) for d in jax.devices()]),
        gains=dict(names=list(spec.gains.names), box=dict(zip(spec.gains.names, spec.gains.box, strict=True)),
                   initial=result.gains_initial, tuned=result.gains_tuned,
                   z_initial=result.z_initial, z_tuned=result.z_tuned,
                   feasibility="log-box map z -> gains: k_o l_o <= (1 - margin) theta^3, "
                   "M >= (1 + margin) L, l >= (1 + margin) max|e(0)|, all gains > 0",
                   margin=spec.gains.margin, e0_max=spec.gains.e0_max),
        objective=dict(weights=spec.objective.__dict__, normalisers=result.norm,
                       aggregate=spec.aggregate, cvar_alpha=spec.cvar_alpha),
        optimizer=dict(iterations=spec.iterations, batch=spec.batch,
                       learning_rate=spec.learning_rate, schedule=spec.schedule,
                       clip_norm=spec.clip_norm, eval_every=spec.eval_every, seed=spec.seed,
                       minibatch_seed=spec.minibatch_seed),
        sets=dict(train=spec.n_train, validation=spec.n_validation, test=spec.n_test),
        history=result.history,
        metrics={k: dict(before=v["before"], after=v["after"]) for k, v in result.metrics.items()},
        test_per_scenario=dict(before={k: test["per_scenario_before"][k] for k in REPORTED},
                               after={k: test["per_scenario_after"][k] for k in REPORTED}),
        simulations=result.simulations,
    )  # fmt: skip
    if config.fits:  # the fit files of [plant]/[model] fit: path, sha256, model, gauges
        report["run"]["fits"] = config.fits
    with clock.phase("write"):
        write_text(out / "tuned.toml", text)
        copy_config(out, source)

    figures = []
    if not args.no_figures:
        name = args.config.stem
        ise = np.asarray(test["per_scenario_before"]["ise"])
        i = int(np.argsort(ise)[len(ise) // 2])  # the median scenario of the initial gains
        with clock.phase("compute"):
            d = jax.tree.map(lambda a: a[i], sets["test"])
            tr = [trajectory(p, d, s, spec).signals for p in (config.params, result.params_tuned)]
        with clock.phase("figures"):
            from piezojax.plots import tune as tune_plots

            tune_plots.plot_learning_curve(result.history, out / "learning_curve.png",
                                           title=f"{name}: objective while tuning")  # fmt: skip
            tune_plots.plot_test_distributions(
                test["per_scenario_before"], test["per_scenario_after"], l,
                out / "test_distributions.png",
                title=f"{name}: {spec.n_test} held-out test scenarios",
            )  # fmt: skip
            tune_plots.plot_trajectory_pair(*tr, l, out / "trajectory.png",
                                            title=f"{name}: test scenario {i} (median ISE "
                                            "before)")  # fmt: skip
        figures = ["learning_curve.png", "test_distributions.png", "trajectory.png"]
    report["run"] = clock.record(report["run"])
    write_json(out / "tune.json", report)
    out = staged.commit()
    b, a = test["before"], test["after"]
    print(f"tuned {', '.join(spec.gains.names)} in {result.wall_time_s:.1f} s; test set "
          f"({spec.n_test}): mean ISE {b['mean_ise']:.4g} -> {a['mean_ise']:.4g} mN^2 s, "
          f"mean effort {b['mean_effort']:.4g} -> {a['mean_effort']:.4g} V^2/s, |e| < l held "
          f"{b['barrier_held']} -> {a['barrier_held']} of {b['n']}")  # fmt: skip
    print(f"  wrote tuned.toml, tune.json, config.toml and {len(figures)} figures to {out}")
    return EXIT_OK
