"""``piezojax fit`` and ``piezojax predict`` (registered into ``piezojax.cli``).

``fit CONFIG.toml [--data FILE.csv] --out DIR [--force]``
    Fit the model of CONFIG.toml (``piezojax.config.fit``) to one record and write
    ``DIR/fit.json`` (``model``, ``params`` (all, fixed ones too), ``std_errors``,
    ``correlation``, ``rmse``, ``nrmse``, ``iterations``, ``wall_time_s``, ``gauge``, the
    identifiability diagnostics and the ``settings`` that ``predict`` needs),
    ``DIR/prediction.csv`` (time, input, measured and simulated output), ``DIR/config.toml``
    (verbatim) and the figures ``output.png``, ``residual.png``, ``loop.png``. Everything is
    checked and computed before the first file is written.

``predict FIT.json --data INPUT.csv --out PRED.csv [--force]``
    Free-run the fitted model on a new input record (same column names and units as the fit);
    write the time column and the predicted output column; print rmse and nrmse when the file
    has the measured output. The initial state is the fit's (its first record's): state it, or
    start the new record after a zero-input lead-in (SPEC §7).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import warnings

import jax
import numpy as np

from piezojax import __version__
from piezojax.cli.common import (
    CONFIG,
    EXIT_OK,
    FORCE,
    NO_FIGURES,
    OUT,
    arg,
    config_folder,
    error,
    output_dir,
    path_arg,
    subcommand,
    timings,
)
from piezojax.config.common import ConfigError
from piezojax.config.fit import fit_dtype_of, parse_fit_config, read_config_bytes
from piezojax.identify.engine import fit
from piezojax.identify.models import get_model
from piezojax.identify.records import load_record, unit_factor
from piezojax.identify.simulate import predict
from piezojax.io import write_bytes, write_csv, write_json

DATA = arg("--data", type=path_arg, metavar="FILE.csv",
           help="the record to fit (overrides the config's [data] file)")  # fmt: skip


def _enable_x64(dtype: str) -> None:
    if dtype == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)


@subcommand("fit", "fit a model's parameters to a measured record", CONFIG, DATA, OUT, FORCE,
            NO_FIGURES)  # fmt: skip
def run_fit(args: argparse.Namespace) -> int:
    """Fit the model described by CONFIG.toml to a record (``--data`` or the config's file) and
    write DIR/fit.json (parameters, error bars, correlation, rmse, nrmse, gauge, ...),
    DIR/prediction.csv, DIR/config.toml and the figures output.png, residual.png, loop.png.
    A fit that did not converge writes them too (fit.json has converged = false and the reason
    in message) and exits 1 with one error line."""
    clock = timings(args)
    with clock.phase("parse"):
        raw, source = read_config_bytes(args.config)  # once: a pipe works too
        _enable_x64(fit_dtype_of(raw))
        cfg = parse_fit_config(raw, base=config_folder(args.config))
        d = cfg.data
        path = args.data or d.file
        rec = cfg.record(path)
        model_units = dict(time="s", input=cfg.model.input_unit, output=cfg.model.output_unit)
        staged = output_dir(args, args.config, path)

    with clock.phase("compute"):
        with warnings.catch_warnings():
            # non-convergence is reported below as the command's one error line, not a warning
            warnings.filterwarnings("ignore", message="the fit did not converge")
            res = fit(cfg.model, [rec], cfg.specs, cfg.options)
        o = cfg.options
        y_sim = predict(cfg.model, res.scalar_params(), rec, method=o.method,
                        substeps=o.substeps, sampling=o.sampling)  # fmt: skip
    mask = (rec.t - rec.t[0]) >= o.warmup
    settings = dict(
        model=cfg.model.name, method=o.method, substeps=o.substeps, sampling=o.sampling,
        dtype=cfg.dtype, columns=dict(time=d.time, input=d.input, output=d.output),
        units=d.units, t_start=float(rec.t[0]), t_end=float(rec.t[-1]), warmup=o.warmup,
        data=str(path), n_samples=int(rec.t.size), dt=rec.dt,
    )  # fmt: skip
    summary = res.as_dict()
    summary["correlation"] = dict(names=list(res.free_names), matrix=summary["correlation"])
    if cfg.model.physical is not None:
        summary["physical_params"] = cfg.model.physical(res.scalar_params(), u0=float(rec.u[0]))
    summary.update(settings=settings, piezojax_version=__version__, jax_version=jax.__version__)

    out = staged.path
    with clock.phase("write"):
        back = {r: 1.0 / unit_factor(d.units[r], model_units[r]) for r in model_units}
        write_csv(out / "prediction.csv", {
            d.time: rec.t * back["time"], d.input: rec.u * back["input"],
            d.output: rec.y * back["output"], f"{d.output}_model": y_sim * back["output"],
        })  # fmt: skip
        write_bytes(out / "config.toml", source)
    units = model_units
    figs = []
    if not args.no_figures:
        with clock.phase("figures"):
            from piezojax.plots import fit as fit_plots

            figs = fit_plots.plot_fit(
                rec.t, rec.u, rec.y, y_sim, out, mask=mask, title=pathlib.Path(args.config).stem,
                input_label=f"{cfg.model.input_name} [{units['input']}]",
                output_label=f"{cfg.model.output_name} [{units['output']}]",
            )  # fmt: skip
    summary["run"] = clock.record({})
    write_json(out / "fit.json", summary)
    out = staged.commit()

    print(f"fitted model '{cfg.model.name}' to {path} ({rec.t.size} samples) in "
          f"{res.wall_time_s:.1f} s: {res.message}")  # fmt: skip
    print(f"  rmse = {res.rmse:.6g} {units['output']}, nrmse = {res.nrmse:.4%}, "
          f"{res.warm_start_steps} Adam steps + {res.iterations} LM iterations")  # fmt: skip
    print(f"  gauge: {res.gauge}")
    print("  | parameter | value | std error |")
    print("  |---|---|---|")
    for n, v in res.scalar_params().items():
        se, side = res.std_errors.get(n), res.at_bound.get(n)
        what = "fixed" if se is None else f"at its {side} bound" if side else f"{se:.3g}"
        print(f"  | {n} | {v:.6g} | {what} |")
    if "physical_params" in summary:
        phys = ", ".join(f"{k} = {_number(v)}" for k, v in summary["physical_params"].items())
        print(f"  physical parameters (no error bars): {phys}")
    print(f"  wrote fit.json, prediction.csv, config.toml and {len(figs)} figure(s) to {out}")
    if not res.converged:
        # Decision: a fit that did not converge still writes its outputs (fit.json with
        # "converged": false and the reason in "message"), so that it can be inspected or
        # restarted from; the command then says so in one line and exits 1.
        error(f"{res.message} (fit.json written with converged = false to {out})")
        return EXIT_NOT_CONVERGED
    return EXIT_OK


#: Exit code of a fit that did not converge (its outputs are written).
EXIT_NOT_CONVERGED = 1


def _number(v) -> str:
    """A physical parameter for the report: a number, or a list of numbers (the
    Prandtl-Ishlinskii model's thresholds and weights)."""
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_number(x) for x in v) + "]"
    if isinstance(v, (int, float, np.floating, np.integer)):
        return f"{v:.6g}"
    return str(v)


PRED_OUT = arg("--out", "-o", type=path_arg, required=True, metavar="PRED.csv",
               help="the predicted output (refused if it exists, unless --force)")  # fmt: skip
FORCE_FILE = arg("--force", action="store_true", help="overwrite PRED.csv if it exists")


def _check_prediction_path(args: argparse.Namespace) -> None:
    """Refuse a PRED.csv that exists (without --force), is a directory, or is an input."""
    out = pathlib.Path(args.out).resolve()
    for item in (args.fit_json, args.data):
        if pathlib.Path(item).resolve() == out:
            raise ConfigError(f"--out {args.out} is an input of this run ({item}); "
                              "give another file name")  # fmt: skip
    if out.is_dir():
        raise ConfigError(f"--out {args.out} is a directory; give a file name such as pred.csv")
    if out.exists() and not args.force:
        raise ConfigError(f"{args.out} exists; pass --force to overwrite it")


@subcommand("predict", "free-run a fitted model on a new input record",
            arg("fit_json", type=path_arg, metavar="FIT.json", help="a fit's fit.json"),
            arg("--data", type=path_arg, required=True, metavar="INPUT.csv",
                help="the input record (output column optional)"),
            PRED_OUT, FORCE_FILE)  # fmt: skip
def run_predict(args: argparse.Namespace) -> int:
    """Free-run the model of FIT.json on the input of INPUT.csv and write the time and predicted
    output columns to PRED.csv; print rmse and nrmse when INPUT.csv has the measured output."""
    try:
        summary = json.loads(pathlib.Path(args.fit_json).read_text())
        s = summary["settings"]
        params = summary["params"]
        cols, units = s["columns"], s["units"]
        model = get_model(s["model"])
    except json.JSONDecodeError as err:
        raise ConfigError(f"{args.fit_json}: not valid JSON: {err}") from None
    except (KeyError, TypeError) as err:
        raise ConfigError(f"{args.fit_json}: not a piezojax fit.json (missing key {err})") from None
    _enable_x64(s.get("dtype", "float64"))
    _check_prediction_path(args)
    missing = [n for n in model.param_names if n not in params]
    if missing:
        raise ConfigError(f"{args.fit_json}: params lack {', '.join(missing)}")
    model_units = dict(time="s", input=model.input_unit, output=model.output_unit)
    rec = load_record(args.data, time=cols["time"], input=cols["input"], output=cols["output"],
                      units=units, model_units=model_units, output_required=False)  # fmt: skip
    p = {n: (v[0] if isinstance(v, list) else v) for n, v in params.items()}
    y_sim = predict(model, p, rec, method=s["method"], substeps=s["substeps"],
                    sampling=s["sampling"])  # fmt: skip
    if not np.all(np.isfinite(y_sim)):
        raise ValueError("the free-run prediction is not finite (the model diverged on this input)")
    back = {r: 1.0 / unit_factor(units[r], model_units[r]) for r in model_units}
    write_csv(
        args.out, {cols["time"]: rec.t * back["time"], cols["output"]: y_sim * back["output"]}
    )
    print(f"predicted {rec.t.size} samples of '{cols['output']}' with model '{model.name}' "
          f"into {args.out}")  # fmt: skip
    if rec.y is not None:
        e = y_sim - rec.y
        rmse = float(np.sqrt(np.mean(e * e)))
        print(f"  rmse = {rmse:.6g} {model_units['output']}, nrmse = {rmse / np.std(rec.y):.4%}")
    return EXIT_OK
