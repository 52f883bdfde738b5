"""README results of gain tuning (configs/tune_paper.toml), all measured in this run:

1. the letter's barrier law tuned by gradient descent: test-set mean ISE, |e| < l, mean effort,
   before and after;
2. gradient tuning against random search over the same gain box with the same number of
   closed-loop simulations, over several seeds (``[tune.random_search] seeds``): the best
   training objective each reaches, and how many simulations random search needs to match;
3. the proposed law, PI+FF and SMC+FF, each tuned by the same machinery (same training,
   validation and test sets, same objective and normalisers — the letter's barrier law's —
   the observer gains tuned with each law, SMC's sign smoothed while training only);
4. the wall time of ``piezojax tune configs/tune_paper.toml`` (run as a subprocess, end to end).

    python experiments/tune_paper.py --out results/tune_paper [--skip-cli]

Simulation counts: a gradient step on a batch of b scenarios counts b simulations (it costs
about 3-4 forward runs), a validation b more; a random-search candidate counts one per training
scenario (it is scored on the whole training set, the best-informed random search possible).
"""

import argparse
import dataclasses
import pathlib
import subprocess
import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from piezojax._xla.flags import use_small_loops  # noqa: E402

use_small_loops()  # XLA:CPU's one-kernel loops, before the first computation (xla_flags)

from piezojax.config.tune import load_tune_config, parse_tune_config  # noqa: E402
from piezojax.io import prepare_output_dir, write_json  # noqa: E402
from piezojax.plots.tune import (  # noqa: E402
    plot_law_comparison,
    plot_learning_curve,
    plot_search_comparison,
    plot_test_distributions,
)
from piezojax.studies.tune import (  # noqa: E402
    SET_TAGS,
    Tuner,
    draw_set,
    random_search,
    summary,
    tune,
)

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "tune_paper.toml"


def law_config(raw: dict, law: str) -> dict:
    """The tuning config of ``law`` with the same scenarios, objective and optimiser; the
    observer's gains tuned with it, the law's own gains from the letter (SPEC §3)."""
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    raw["tune"] = dict(raw["tune"])
    if law == "blf":
        return raw
    obs = ["theta", "l_o", "k_o"]
    own = dict(pi_ff=dict(k_p=[1.0, 500.0], k_i=[0.01, 500.0]),
               smc_ff=dict(beta=[1.0, 200.0], alpha=[0.1, 200.0]))[law]  # fmt: skip
    raw["controller"] = dict(kind=law, l=raw["controller"]["l"])
    raw["tune"]["gains"] = obs + list(own)
    raw["tune"]["box"] = {**{k: raw["tune"]["box"][k] for k in obs}, **own}
    return raw


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/tune_paper")
    ap.add_argument("--skip-cli", action="store_true", help="do not time the CLI (result 4)")
    args = ap.parse_args()
    out = prepare_output_dir(args.out, force=True)
    config, spec, rs_opts = load_tune_config(CONFIG)
    import tomllib

    raw = tomllib.loads(CONFIG.read_text())
    s = config.settings
    sets = {k: draw_set(spec, k, config.params, config.scenario, s.t_end) for k in SET_TAGS}
    report = dict(config=str(CONFIG.relative_to(ROOT)), devices=[str(d) for d in jax.devices()])

    # 1 + 2 (gradient side): the main run and its reseeded minibatch orders
    seeds = list(rs_opts.get("seeds", [0, 1, 2]))
    tuner = Tuner(spec, config.params, config.scenario, s)
    grads, runs = [], []
    for seed in seeds:
        sp = dataclasses.replace(spec, minibatch_seed=seed)
        t0 = time.perf_counter()
        res = tune(sp, config.params, config.scenario, s, progress=False, sets=sets, tuner=tuner)
        wall = time.perf_counter() - t0
        # the full training-set objective of the gains at every validation, against simulations
        h = res.history
        per_val = [0] + [h["simulations"][i - 1] for i in h["validation_iteration"][1:]]
        n_val = sp.n_validation
        sims = [g + n_val * (j + 1) for j, g in enumerate(per_val)]
        train_obj = [tuner.cost(tuner.evaluate(z, sets["train"]), res.norm)[0] for z in h["z"]]
        best_sel = []  # the training objective of the gains that validation selects so far
        best_v, cur = np.inf, train_obj[0]
        for v, c in zip(h["validation"], train_obj, strict=True):
            if v < best_v:
                best_v, cur = v, c
            best_sel.append(cur)
        grads.append(dict(seed=seed, simulations=sims, best=best_sel, wall_time_s=wall,
                          train_objective=res.metrics["train"]["after"]["objective"],
                          test_objective=res.metrics["test"]["after"]["objective"],
                          test=res.metrics["test"]["after"],
                          gains=res.gains_tuned))  # fmt: skip
        runs.append(res)
        print(f"gradient seed {seed}: train objective {grads[-1]['train_objective']:.4f}, test "
              f"{grads[-1]['test_objective']:.4f}, {sims[-1]} simulations, {wall:.1f} s")  # fmt: skip
    main_run = runs[0]
    norm = main_run.norm
    m = main_run.metrics
    report["result1"] = dict(
        gains_initial=main_run.gains_initial, gains_tuned=main_run.gains_tuned,
        **{k: dict(before=m[k]["before"], after=m[k]["after"]) for k in SET_TAGS},
        ise_ratio_test=m["test"]["before"]["mean_ise"] / m["test"]["after"]["mean_ise"],
        effort_ratio_test=m["test"]["after"]["mean_effort"] / m["test"]["before"]["mean_effort"],
        wall_time_s=grads[0]["wall_time_s"], history=main_run.history,
    )  # fmt: skip
    tp, ta = m["test"]["per_scenario_before"], m["test"]["per_scenario_after"]
    l = float(config.params.controller.l)
    plot_learning_curve(main_run.history, out / "learning_curve.png",
                        title="tune_paper: objective while tuning (seed 0)")  # fmt: skip
    plot_test_distributions(tp, ta, l, out / "test_distributions.png",
                            title=f"tune_paper: {spec.n_test} held-out test scenarios")  # fmt: skip

    # 2: random search over the same box
    budget = grads[0]["simulations"][-1]
    factor = float(rs_opts.get("budget_factor", 4))
    n_cand = int(np.ceil(factor * budget / spec.n_train))
    randoms = []
    for seed in seeds:
        t0 = time.perf_counter()
        r = random_search(spec, config.params, config.scenario, s, n_cand, seed=seed,
                          draws=sets["train"], norm=norm, tuner=tuner)  # fmt: skip
        wall = time.perf_counter() - t0
        k = np.searchsorted(r["simulations"], budget, "right") - 1  # last candidate in budget
        at_budget = float(r["best_so_far"][k])
        z_eq = r["zs"][int(np.argmin(np.where(np.isfinite(r["costs"][: k + 1]),
                                              r["costs"][: k + 1], np.inf)))]  # fmt: skip
        test_eq = tuner.evaluate(z_eq, sets["test"])
        randoms.append(dict(seed=seed, simulations=r["simulations"], best_so_far=r["best_so_far"],
                            at_equal_budget=at_budget, best=r["best_cost"],
                            best_gains=r["best_gains"], wall_time_s=wall,
                            test_at_equal_budget=dict(summary(test_eq),
                                                      objective=tuner.cost(test_eq, norm)[0])))  # fmt: skip
        print(f"random seed {seed}: best at equal budget ({budget}) {at_budget:.4f}, best of "
              f"{n_cand} ({n_cand * spec.n_train} simulations) {r['best_cost']:.4f}")  # fmt: skip
    target = max(g["train_objective"] for g in grads)  # the worst gradient seed
    needed = []
    for r in randoms:
        hit = np.flatnonzero(np.asarray(r["best_so_far"]) <= target)
        needed.append(int(r["simulations"][hit[0]]) if hit.size else None)
    report["result2"] = dict(gradient=grads, random=randoms, budget=budget,
                             random_candidates=n_cand, target=target,
                             random_simulations_to_match=needed)  # fmt: skip
    plot_search_comparison(grads, randoms, out / "search_comparison.png",
                           title="tune_paper: gradient tuning vs random search, same box")  # fmt: skip

    # 3: each law tuned by the same machinery on the same sets and objective
    rows = []
    for law in ("blf", "pi_ff", "smc_ff"):
        if law == "blf":
            res, wall = main_run, grads[0]["wall_time_s"]
        else:
            c2, sp2, _ = parse_tune_config(law_config(raw, law))
            t0 = time.perf_counter()
            res = tune(sp2, c2.params, c2.scenario, c2.settings, progress=False, sets=sets,
                       norm=norm)  # fmt: skip
            wall = time.perf_counter() - t0
        t = res.metrics["test"]
        rows.append(dict(law=law, gains_initial=res.gains_initial, gains_tuned=res.gains_tuned,
                         before=t["before"], after=t["after"], wall_time_s=wall))  # fmt: skip
        print(f"{law}: test mean ISE {t['before']['mean_ise']:.4g} -> {t['after']['mean_ise']:.4g}"
              f", effort {t['before']['mean_effort']:.4g} -> {t['after']['mean_effort']:.4g}, "
              f"max|e| {t['before']['max_abs_e']:.3f} -> {t['after']['max_abs_e']:.3f}, held "
              f"{t['before']['barrier_held']} -> {t['after']['barrier_held']}/{t['after']['n']}")  # fmt: skip
    report["result3"] = rows
    plot_law_comparison(rows, out / "law_comparison.png",
                        title="tune_paper: each law tuned by the same machinery, test set")  # fmt: skip

    # 4: the CLI end to end
    if not args.skip_cli:
        cli = pathlib.Path(sys.executable).with_name("piezojax")
        t0 = time.perf_counter()
        proc = subprocess.run([str(cli), "tune", str(CONFIG), "--out", str(out / "cli"),
                               "--force", "--no-progress"], capture_output=True, text=True)  # fmt: skip
        report["result4"] = dict(command="piezojax tune configs/tune_paper.toml --out DIR",
                                 wall_time_s=time.perf_counter() - t0, returncode=proc.returncode,
                                 stdout=proc.stdout, cores=len(__import__("os").sched_getaffinity(0)))  # fmt: skip
        print(f"CLI: {report['result4']['wall_time_s']:.1f} s (rc {proc.returncode})")
    write_json(out / "results.json", report)
    print(f"wrote {out}/results.json and figures")


if __name__ == "__main__":
    main()
