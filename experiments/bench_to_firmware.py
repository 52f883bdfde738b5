"""From the bench to the firmware, on the measured actuator, in one command (README "From the
bench to the firmware"; docs/export.md).

1. fit the displacement model to the measured piezo record (``piezojax fit
   configs/fit_piezo.toml``, ``../shared/data/piezo_displacement``);
2. make it the plant, with the object and the compliance of Table I set 1 (p = 1.3 µm/mN,
   c_ob = 1 mN·s/µm, k_ob = 1/3.738 mN/µm: an assumption, a free-motion record has no contact
   force), and the model that the observer and the controller assume;
3. tune the barrier-Lyapunov law in the sampled mode with the held measurement at Ts = 1 ms
   (``piezojax tune`` on ``configs/tune_bench.toml`` with ``[plant] fit`` = step 1's fit.json);
4. export the tuned law as C99 (``piezojax export``, double and float);
5. run the C in the loop against the simulator's plant (software in the loop): at every sample
   the C's v against the JAX controller's from the same state, within the bound derived in
   ``piezojax.export.rounding``;
6. sweep the C-controlled loop against ±20 % uncertainty of every plant parameter (the C in the
   loop of each draw), beside the JAX held loop's sweep of more draws.

Figures: the fitted loop (``fit/loop.png``, written by the fit), the tuned closed loop with the
C controller against JAX (``closed_loop_c_vs_jax.png``), the ECDF of the sweep
(``sweep_ecdf.png``). ``summary.json`` holds every number below and the timings of a controller
step (the compiled C at -O2 on this CPU against the jitted JAX controller at batch 1).

    python experiments/bench_to_firmware.py --out results/bench_to_firmware [--force] \
        [--c-draws 8] [--jax-draws 1000] [--seed 0]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import subprocess
import sys
import tomllib

import jax

jax.config.update("jax_enable_x64", True)
from piezojax._xla.flags import use_small_loops  # noqa: E402

use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation

import numpy as np  # noqa: E402
import tomli_w  # noqa: E402
from tqdm import tqdm  # noqa: E402

import piezojax as pj  # noqa: E402
from piezojax.config.simulation import load_config  # noqa: E402
from piezojax.export import sil  # noqa: E402
from piezojax.export.controller import controller_c  # noqa: E402
from piezojax.io import prepare_output_dir, write_json  # noqa: E402
from piezojax.plots.simulation import new_figure, save_figure  # noqa: E402
from piezojax.sim.digital import controller_init, controller_params  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
FIT_CONFIG = ROOT / "configs" / "fit_piezo.toml"
TUNE_CONFIG = ROOT / "configs" / "tune_bench.toml"


def piezojax_cli(*argv) -> None:
    """Run one ``piezojax`` command as a user would (a fresh process); stop on failure."""
    cmd = [sys.executable, "-m", "piezojax", *map(str, argv)]
    print("$ piezojax", " ".join(map(str, argv)), flush=True)
    proc = subprocess.run(cmd, cwd=ROOT, text=True, capture_output=True)
    if proc.returncode != 0:
        sys.exit(f"piezojax {argv[0]} failed (exit {proc.returncode}):\n{proc.stderr}")
    print(proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else "", flush=True)


def tune_config(out: pathlib.Path, fit_json: pathlib.Path) -> pathlib.Path:
    """configs/tune_bench.toml with its ``[plant] fit`` pointing at this run's fit."""
    raw = tomllib.loads(TUNE_CONFIG.read_text())
    raw["plant"]["fit"] = str(fit_json.resolve())
    path = out / "tune_bench.toml"
    path.write_text(tomli_w.dumps(raw))
    return path


def perturbed(config, rng: np.random.Generator, relative: float):
    """``config`` with every physical parameter of its true plant times 1 + r U(-1, 1); the
    observer and the controller keep their model."""
    P = config.params.plant
    values = {k: float(v) * (1.0 + relative * rng.uniform(-1.0, 1.0))
              for k, v in P.as_dict().items()}  # fmt: skip
    plant = pj.PlantParams.create(**values)
    params = dataclasses.replace(config.params, plant=plant)
    return dataclasses.replace(config, params=params)


def ecdf(x: np.ndarray):
    x = np.sort(np.asarray(x, float))
    return x, np.arange(1, x.size + 1) / x.size


def plot_closed_loop(res, res32, path: pathlib.Path) -> pathlib.Path:
    fig, ax = new_figure(3, 1, sharex=True)
    ax[0].plot(res.t, res.f_ref, "k--", lw=1, label="$f^d$")
    ax[0].plot(res.t, res.f, lw=1.2, label="f, C controller (double)")
    ax[0].plot(res.t, res.f_loop, ":", lw=1.2, label="f, JAX held loop")
    ax[0].set_ylabel("force [mN]")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[1].plot(res.t, res.e, lw=1, label="double")
    ax[1].plot(res32.t, res32.e, lw=1, alpha=0.8, label="float")
    for s in (-1, 1):
        ax[1].axhline(s * res.l, color="r", ls="--", lw=0.8)
    ax[1].set_ylabel("e = f - $f^d$ [mN]")
    ax[1].legend(loc="upper right", fontsize=8)
    for r, label in ((res, "double"), (res32, "float")):
        ratio = np.abs(r.v_c - r.v_jax) / np.where(r.tol_v > 0, r.tol_v, np.inf)
        ax[2].plot(r.t, ratio, lw=0.6, label=label)
    ax[2].set_ylim(0.0, 1.05)
    ax[2].set_ylabel("|v_C - v_JAX| / bound")
    ax[2].set_xlabel("t [s]")
    ax[2].legend(loc="upper right", fontsize=8)
    fig.suptitle("The tuned barrier law as C in the loop against the fitted actuator")
    return save_figure(fig, path)


def plot_ecdf(c_max_e, jax_max_e, l: float, path: pathlib.Path) -> pathlib.Path:
    fig, ax = new_figure()
    for x, label in ((jax_max_e, f"JAX held loop, {len(jax_max_e)} draws"),
                     (c_max_e, f"C controller in the loop, {len(c_max_e)} draws")):  # fmt: skip
        xs, p = ecdf(np.asarray(x) / l)
        ax.step(xs, p, where="post", label=label)
    ax.axvline(1.0, color="r", ls="--", lw=0.8, label="barrier |e| = l")
    ax.set_xscale("log")
    ax.set_xlabel("max |e| / l after the first second (the initial error decays within it)")
    ax.set_ylabel("fraction of draws")
    ax.set_title("±20 % on every plant parameter around the fitted actuator")
    ax.legend(loc="lower right", fontsize=8)
    return save_figure(fig, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/bench_to_firmware", type=pathlib.Path)
    ap.add_argument("--force", action="store_true", help="replace a previous output")
    ap.add_argument("--c-draws", type=int, default=8, help="sweep draws with the C in the loop")
    ap.add_argument("--jax-draws", type=int, default=1000, help="sweep draws of the JAX loop")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    out = prepare_output_dir(args.out, args.force).resolve()

    # 1-4: the three commands of the README
    piezojax_cli("fit", FIT_CONFIG, "--out", out / "fit")
    piezojax_cli("tune", tune_config(out, out / "fit" / "fit.json"), "--out", out / "tune",
                 "--no-progress")  # fmt: skip
    tuned = out / "tune" / "tuned.toml"
    for precision in ("float64", "float32"):
        piezojax_cli("export", tuned, "--out", out / f"firmware_{precision}", "--precision",
                     precision)  # fmt: skip
    exported = json.loads((out / "firmware_float64" / "export.json").read_text())

    # 5: software in the loop, 10 s of the letter's scenario
    config = load_config(tuned)
    res = sil.run_sil(config, "float64")
    res32 = sil.run_sil(config, "float32")
    figures = [plot_closed_loop(res, res32, out / "closed_loop_c_vs_jax.png")]

    # 6: the sweep, the C in the loop of each draw, and the JAX held loop with more draws
    s = config.settings
    ctrl = controller_c(controller_params(config.params, s),
                        controller_init(config.params, config.scenario, s), "float64")  # fmt: skip
    (out / "sweep_build").mkdir()
    built = sil.build(ctrl, out / "sweep_build")
    rng = np.random.default_rng(args.seed)
    c_rows = []
    for _ in tqdm(range(args.c_draws), desc="C in the loop", unit="draw"):
        r = sil.run_sil(perturbed(config, rng, 0.2), "float64", controller=built)
        c_rows.append(dict(max_abs_e=r.max_abs_e, max_abs_e_after_1s=r.max_abs_e_after_1s,
                           barrier_held=r.barrier_held, worst_ratio=r.worst_ratio))  # fmt: skip
    spec = pj.SweepSpec(pj.ScenarioDistribution(plant=pj.PlantUncertainty(relative=0.2)),
                        draws=args.jax_draws, seed=args.seed)  # fmt: skip
    sweep = pj.run_sweep(spec, config.params, config.scenario, s)
    # after the first second: before it, every draw's max|e| is the initial error e(0)
    jax_max_e = np.asarray(sweep.columns["max_abs_e_after_1s"], float)
    l = float(config.params.controller.l)
    figures.append(plot_ecdf([r["max_abs_e_after_1s"] for r in c_rows], jax_max_e, l,
                             out / "sweep_ecdf.png"))  # fmt: skip

    # the figures the README reports
    # the inputs of a run: the test vectors' rows (y, f_ref, f_ref_rate), 1000 samples
    vec = np.genfromtxt(out / "firmware_float64" / "test_vectors.csv", delimiter=",", names=True)
    inputs = np.column_stack([vec["y"], vec["f_ref"], vec["f_ref_rate"]])
    t_c = sil.time_c_step(ctrl, inputs)
    t_jax = sil.time_jax_step(ctrl, inputs)
    summary = dict(
        fit=json.loads((out / "fit" / "fit.json").read_text()).get("metrics", {}),
        tuned_gains=json.loads((out / "tune" / "tune.json").read_text())["gains"],
        sil_float64=res.summary(), sil_float32=res32.summary(),
        float32_vs_float64_max_dev_e=float(np.max(np.abs(res32.e - res.e))),
        sweep=dict(
            relative=0.2, seed=args.seed,
            c_draws=len(c_rows), c_rows=c_rows,
            jax_max_abs_e_after_1s_quantiles=dict(zip(("50", "90", "99", "100"), np.quantile(
                jax_max_e, [0.5, 0.9, 0.99, 1.0]).tolist(), strict=True)),
            c_barrier_held=float(np.mean([r["barrier_held"] for r in c_rows])),
            c_worst_ratio=float(max(r["worst_ratio"] for r in c_rows)),
            jax_draws=int(jax_max_e.size),
            jax_barrier_held=float(np.mean(np.asarray(sweep.columns["barrier_held"], bool))),
        ),
        flops_per_step=exported["flops_per_step"], state_bytes=exported["state_bytes"],
        timing_c=t_c, timing_jax=t_jax,
        figures=[str(p.relative_to(out)) for p in figures] + ["fit/loop.png"],
    )  # fmt: skip
    write_json(out / "summary.json", summary)
    print(json.dumps({k: summary[k] for k in ("sil_float64", "sweep", "flops_per_step",
                                              "state_bytes", "timing_c", "timing_jax")},
                     indent=1))  # fmt: skip
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
