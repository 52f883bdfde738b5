"""``piezojax compare`` (registered into ``piezojax.cli``).

``compare CONFIG.toml [CONFIG2.toml ...] --out DIR [--data FILE.csv] [--force]``
    Fit several models on the same record and split (``piezojax.identify.compare``) and write
    ``DIR/compare.json`` (the table, every model's fitted parameters, error bars, physical
    parameters, warnings and configuration), ``DIR/compare.csv`` and ``DIR/compare.md`` (the
    table: training and held-out NRMSE, free parameters, AIC, BIC, wall time) and
    ``DIR/loops.png`` (measured vs fitted loops on the held-out window, one panel per model, and
    the residuals). CONFIG is one compare file (a ``[compare]`` table listing fit configurations
    and the held-out window) or a list of fit configurations (held out: from the end of the
    latest fit window to the end of the record). Everything is checked before the first fit and
    computed before the first file is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib

import jax

from piezojax import __version__
from piezojax.cli.common import EXIT_OK, FORCE, OUT, arg, output_dir, path_arg, subcommand, timings
from piezojax.config.compare import load_compare_config
from piezojax.config.fit import peek_fit_dtype
from piezojax.identify.compare import compare_models, save_comparison, table_markdown

CONFIGS = arg("configs", type=path_arg, nargs="+", metavar="CONFIG.toml",
              help="a compare file ([compare] table) or one or more fit configurations")  # fmt: skip
DATA = arg("--data", type=path_arg, metavar="FILE.csv",
           help="the record (overrides the configs' [data] file)")  # fmt: skip


@subcommand("compare", "fit several models on one record and tabulate them", CONFIGS, OUT, DATA,
            FORCE)  # fmt: skip
def run_compare(args: argparse.Namespace) -> int:
    """Fit every model of CONFIG.toml (a compare file, or a list of fit configurations) on the
    same record and split, and write DIR/compare.json, DIR/compare.csv, DIR/compare.md (train
    and held-out NRMSE, free parameters, AIC, BIC, wall time) and DIR/loops.png."""
    clock = timings(args)
    with clock.phase("parse"):
        for p in args.configs:
            if not pathlib.Path(p).is_file():
                raise FileNotFoundError(2, "No such file or directory", str(p))
        spec = load_compare_config(args.configs)
        if any(peek_fit_dtype(e.path) == "float64" for e in spec.entries if e.path):
            if not jax.config.jax_enable_x64:
                jax.config.update("jax_enable_x64", True)
        if args.data is not None:
            spec = dataclasses.replace(spec, data=args.data)
        record = spec.entries[0].config.record(spec.data, window=False)
        staged = output_dir(
            args,
            *args.configs,
            spec.data or spec.entries[0].config.data.file,
            *(e.path for e in spec.entries),
        )
    with clock.phase("compute"):
        result = compare_models(spec, record)
    out = staged.path
    extra = dict(configs=[str(p) for p in args.configs], data=str(spec.data or
                 spec.entries[0].config.data.file), piezojax_version=__version__,
                 jax_version=jax.__version__)  # fmt: skip
    # the files and loops.png are written together after the timings are taken (write and
    # figures are not in them)
    extra["run"] = clock.record({})
    figs = save_comparison(result, out, extra)
    out = staged.commit()
    print(table_markdown(result), end="")
    t0, t1 = result["test_window"]
    print(f"lowest held-out NRMSE ({t0:g} <= t < {t1:g} s): {result['best']}")
    print(f"  wrote compare.json, compare.csv, compare.md and {len(figs)} figure(s) to {out}")
    return EXIT_OK
