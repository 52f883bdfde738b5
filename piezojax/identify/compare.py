r"""Fit several models to the same record and split, and tabulate how well each does.

A comparison (``piezojax.config.compare.CompareSpec``) is a list of fit configurations
(``piezojax.config.fit``, one per model) that read the same record, and a held-out window
$[t_0, t_1)$ after their fit windows. For each model the engine
(``piezojax.identify.engine.fit``) fits it on its configuration's window, then the fitted model
free-runs from the start of that window through the held-out one (the held-out second is a
continuation of the same simulation, not a restart), and the table collects:

- ``nrmse_train``: the fit's NRMSE on its loss window, $\sqrt{\text{SSR}/n}/s_y$;
- ``nrmse_test``: $\text{RMS}(\hat y - y)/\text{std}(y)$ on $t_0 \le t < t_1$;
- ``n_params`` $k$: free parameters, initial states included;
- ``aic`` $= n \ln(\text{SSR}/n) + 2k$ and ``bic`` $= n \ln(\text{SSR}/n) + k \ln n$: $-2$
  times the Gaussian log-likelihood at the maximum-likelihood noise variance
  $\hat\sigma^2 = \text{SSR}/n$, constants $n(1 + \ln 2\pi)$ dropped, with SSR the sum of
  squared output errors on the $n$ training samples [µm²]; ``delta_aic``, ``delta_bic``
  relative to the smallest. Both assume independent errors: on tens of thousands of strongly
  correlated samples of one periodic input (SPEC §7) their penalty is negligible and they
  favour the largest model, so choose by held-out error first;
- ``rms_smooth_test`` [output units]: the RMS of the held-out residual after a centred 50 ms
  moving average (``smooth_s``): the model error with the (broadband) sensor noise mostly
  averaged out, which separates models whose NRMSE all sit near the noise floor;
- ``delta_nrmse_test`` $\pm$ ``delta_nrmse_test_se``: the held-out NRMSE minus the best
  model's, as the mean $\pm$ standard error over ``blocks`` (10) consecutive blocks of the
  held-out window of the paired per-block differences (both models see the same noise, so the
  pairing removes most of it); an indication of what one held-out window can resolve, not a
  test: residuals correlate beyond a block;
- ``wall_time_s`` of the fit, ``converged``, and the fit's warnings.

``compare_models`` is the Python API; ``piezojax.config.compare.load_compare_config`` reads
the TOML format of ``piezojax compare`` (``piezojax.cli.compare``).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import pathlib
import time
import warnings
from typing import Any

import numpy as np

from piezojax.config.common import ConfigError
from piezojax.config.compare import CompareSpec, ModelEntry
from piezojax.identify.engine import fit
from piezojax.identify.records import Record
from piezojax.identify.simulate import predict


def information_criteria(ssr: float, n: int, k: int) -> tuple[float, float]:
    r"""$(\text{AIC}, \text{BIC}) = (n \ln(\text{SSR}/n) + 2k,\; n \ln(\text{SSR}/n) + k \ln n)$."""
    ll = n * math.log(ssr / n)
    return ll + 2 * k, ll + k * math.log(n)


def _nrmse(e, y) -> float:
    return float(np.sqrt(np.mean(e * e)) / np.std(y))


def smoothed_rms(e: np.ndarray, dt: float, smooth_s: float = 0.05) -> float:
    """RMS of ``e`` after a centred moving average over ``smooth_s`` seconds (the ends, where
    the window is incomplete, are dropped)."""
    w = max(1, int(round(smooth_s / dt)))
    if e.size <= w:
        return float(np.sqrt(np.mean(e * e)))
    es = np.convolve(e, np.ones(w) / w, mode="valid")
    return float(np.sqrt(np.mean(es * es)))


def fit_one(
    entry: ModelEntry,
    record: Record,
    test_start: float,
    test_end: float,
    *,
    progress=False,
    smooth_s: float = 0.05,
    blocks: int = 10,
) -> dict[str, Any]:
    """Fit one model on its window of the whole ``record`` and score it on the held-out window
    (module docstring); returns the table row plus ``params``, ``std_errors``, ``physical``,
    the ``prediction`` (t, u, y, y_model from the fit window's start through ``test_end``)."""
    cfg = entry.config
    d, o = cfg.data, cfg.options
    t_fit0 = max(d.t_start, float(record.t[0]))
    t_fit1 = min(d.t_end, test_start)
    train = record.window(t_fit0, t_fit1)
    opts = dataclasses.replace(o, progress=progress)
    t_wall = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = fit(cfg.model, [train], cfg.specs, opts)
    wall = time.perf_counter() - t_wall
    scored = record.window(t_fit0, test_end)
    y_hat = predict(cfg.model, res.scalar_params(), scored, method=o.method,
                    substeps=o.substeps, sampling=o.sampling)  # fmt: skip
    test = scored.t >= test_start
    if test.sum() < 2:
        raise ConfigError(f"the held-out window [{test_start}, {test_end}) s has fewer than two "
                          "samples of the record")  # fmt: skip
    finite = bool(np.all(np.isfinite(y_hat)))
    e = y_hat - scored.y
    n, k = res.n_samples, len(res.free_names)
    ssr = res.rmse**2 * n
    aic, bic = information_criteria(ssr, n, k) if ssr > 0 else (-math.inf, -math.inf)
    physical = None
    if cfg.model.physical is not None:
        physical = cfg.model.physical(res.scalar_params(), u0=float(train.u[0]))
    return dict(
        label=entry.label, model=cfg.model.name, n_params=k, n_train=n,
        nrmse_train=res.nrmse, rmse_train=res.rmse,
        nrmse_test=_nrmse(e[test], scored.y[test]) if finite else math.inf,
        rmse_test=float(np.sqrt(np.mean(e[test] ** 2))) if finite else math.inf,
        rms_smooth_test=smoothed_rms(e[test], record.dt, smooth_s) if finite else math.inf,
        block_nrmse_test=[
            float(np.sqrt(np.mean(b * b)) / np.std(scored.y[test])) if finite else math.inf
            for b in np.array_split(e[test], blocks)
        ],
        aic=aic, bic=bic, wall_time_s=wall, converged=res.converged,
        iterations=res.iterations, message=res.message,
        warnings=[str(w.message) for w in caught],
        fit_window=[float(train.t[0]), float(train.t[-1])],
        params=res.params, std_errors=res.std_errors, physical=physical,
        gauge=res.gauge, near_null=res.near_null, condition_number=res.condition_number,
        config=str(entry.path) if entry.path else None, config_raw=cfg.raw,
        prediction=dict(t=scored.t, u=scored.u, y=scored.y, y_model=y_hat, test=test),
    )  # fmt: skip


def compare_models(
    spec: CompareSpec, record: Record | None = None, *, progress: bool = False, log=None
) -> dict[str, Any]:
    """Fit every model of ``spec`` to ``record`` (default: the first config's whole file, or
    ``spec.data``) and score it on the held-out window. Returns ``rows`` (one dict per model,
    see ``fit_one``, with ``delta_aic``, ``delta_bic`` added), ``test_window`` and ``best``
    (the label with the smallest held-out NRMSE)."""
    if record is None:
        record = spec.entries[0].config.record(spec.data, window=False)
    t_end_fit = max(min(e.config.data.t_end, float(record.t[-1])) for e in spec.entries)
    t0 = spec.test_start if spec.test_start is not None else t_end_fit
    t1 = spec.test_end if spec.test_end is not None else float(record.t[-1]) + record.dt
    if not t0 < t1:
        raise ConfigError(f"the held-out window [{t0}, {t1}) s is empty")
    for e in spec.entries:
        if e.config.data.t_start >= t0:
            raise ConfigError(f"model '{e.label}': its fit window starts at "
                              f"{e.config.data.t_start} s, not before the held-out window "
                              f"[{t0}, {t1}) s")  # fmt: skip
    rows = []
    for e in spec.entries:
        if log:
            log(f"fitting '{e.label}' (model {e.config.model.name}) ...")
        rows.append(fit_one(e, record, t0, t1, progress=progress))
        if log:
            r = rows[-1]
            log(f"  {r['label']}: train {r['nrmse_train']:.3%}, held out {r['nrmse_test']:.3%}, "
                f"{r['n_params']} parameters, {r['wall_time_s']:.1f} s")  # fmt: skip
    for key in ("aic", "bic"):
        best = min(r[key] for r in rows)
        for r in rows:
            r[f"delta_{key}"] = r[key] - best
    best_row = min(rows, key=lambda r: r["nrmse_test"])
    best = best_row["label"]
    for r in rows:
        d = np.asarray(r["block_nrmse_test"]) - np.asarray(best_row["block_nrmse_test"])
        r["delta_nrmse_test"] = r["nrmse_test"] - best_row["nrmse_test"]
        r["delta_nrmse_test_se"] = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else 0.0
    return dict(rows=rows, test_window=[t0, t1], best=best, n_records_samples=int(record.t.size))


#: The table's columns (name in the row, header, format).
TABLE_COLUMNS = (
    ("label", "model", "{}"),
    ("n_params", "free parameters", "{}"),
    ("nrmse_train", "NRMSE train", "{:.3%}"),
    ("nrmse_test", "NRMSE held out", "{:.3%}"),
    ("delta_nrmse_test", "Δ held out vs best ± se", "{:+.3%}"),
    ("rms_smooth_test", "smoothed held-out residual RMS", "{:.4f}"),
    ("aic", "AIC", "{:.0f}"),
    ("bic", "BIC", "{:.0f}"),
    ("delta_aic", "ΔAIC", "{:.0f}"),
    ("delta_bic", "ΔBIC", "{:.0f}"),
    ("wall_time_s", "wall time [s]", "{:.1f}"),
    ("converged", "converged", "{}"),
)


def table_markdown(result: dict[str, Any]) -> str:
    """The comparison as a Markdown table (one line per model, best held-out NRMSE in bold)."""
    t0, t1 = result["test_window"]
    head = [h if k != "nrmse_test" else f"NRMSE held out ({t0:g} ≤ t < {t1:g} s)"
            for k, h, _ in TABLE_COLUMNS]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in result["rows"]:
        cells = []
        for k, _, f in TABLE_COLUMNS:
            v = r[k]
            cell = ("yes" if v else "**no**") if k == "converged" else f.format(v)
            if k == "delta_nrmse_test":
                cell += f" ± {r['delta_nrmse_test_se']:.3%}"
            if k == "nrmse_test" and r["label"] == result["best"]:
                cell = f"**{cell}**"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def summary_json(result: dict[str, Any]) -> dict[str, Any]:
    """The comparison without the prediction arrays (what ``compare.json`` holds)."""
    rows = [{k: v for k, v in r.items() if k != "prediction"} for r in result["rows"]]
    return dict(result, rows=rows, criteria=dict(
        aic="n ln(SSR/n) + 2k", bic="n ln(SSR/n) + k ln n",
        note="SSR: sum of squared output errors on the n training samples; k: free parameters "
        "(initial states included); Gaussian log-likelihood at sigma^2 = SSR/n, constants "
        "dropped. Independent errors assumed: on correlated samples AIC/BIC favour the largest "
        "model, choose by held-out error first."))  # fmt: skip


def save_comparison(result: dict[str, Any], out: pathlib.Path, extra: dict | None = None) -> list:
    """Write ``compare.json`` (``summary_json`` plus ``extra``), ``compare.csv``, ``compare.md``
    and ``loops.png`` (``piezojax.plots.compare``) into the existing directory ``out``, each
    atomically."""
    from piezojax.io import write_json, write_text
    from piezojax.plots import compare as compare_plots

    write_json(out / "compare.json", dict(summary_json(result), **(extra or {})))
    keys = [k for k, _, _ in TABLE_COLUMNS] + ["delta_nrmse_test_se", "model_name", "rmse_test"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(keys)
    for r in result["rows"]:
        vals = [r[k] for k in keys[:-2]] + [r["model"], r["rmse_test"]]
        w.writerow([f"{v:.10g}" if isinstance(v, float) else v for v in vals])
    write_text(out / "compare.csv", buf.getvalue())
    write_text(out / "compare.md", table_markdown(result))
    return compare_plots.plot_comparison(result, out)


__all__ = [
    "TABLE_COLUMNS", "compare_models", "fit_one", "information_criteria", "save_comparison",
    "smoothed_rms", "summary_json", "table_markdown",
]  # fmt: skip
