r"""Benchmark: closed-loop scenario-steps per second of the paper scenario, piezojax vs NumPy vs SciPy.

The paper scenario (SPEC §4: squdel reference, G = 1 disturbance, f(0) = 1.5, h(0) = 2; paper
loop mode, Dormand-Prince 5, dt = 1 ms, 10 s), batched over plant parameters: d_p, p, k_ob, A,
B, Gamma of the true plant drawn ±10 % (uniform, seeded) per scenario, the observer and controller
keeping the nominal model; the reference and disturbance are shared, so their values on the stage
grid are hoisted once. Measured in one run on this machine:

- piezojax, ``jit(vmap(simulate))`` returning only metrics (ISE, IAE, max|e|, u range; the loop
  saves only e and u), float64 and float32, and in float64 also ``vmap(online_metrics)``
  (the metrics accumulated in the scan's carry, as ``piezojax sweep`` runs; rows "online"),
  on 1 CPU device and sharded over 2 forced CPU devices
  (``XLA_FLAGS=--xla_force_host_platform_device_count=2`` is set before JAX starts its
  backend, with XLA:CPU's small-loop kernels as the CLI sets them, ``piezojax._xla.flags``,
  unless ``--xla-default``; the 1-device rows commit the batch to one device, the 2-device
  rows shard it with a ``Mesh`` and ``NamedSharding`` over the batch axis);
- the NumPy implementation of the same scheme (``numpy_reference.simulate_paper``), vectorised
  over the batch, float64, checked against piezojax on batch 1 before it is timed;
- ``scipy.integrate.solve_ivp`` (RK45) on one scenario, integrating the sampled-data loop step
  by step (one solve per 1 ms step with the memories held);
- piezojax's first-call compile time and the cost of ``jax.grad`` of the ISE with respect to the
  controller gains (k1, k2) relative to one forward simulation (batch 1, and batch 64 with a
  summed loss; batch 1024 for the default and the reverse pass only), for each gradient
  strategy of ``GRAD_VARIANTS`` (``piezojax.gradients``): the default ``Auto()`` (forward
  sensitivities within its limits), the reverse pass ``Reverse()`` (each step
  rematerialised), stored residuals ``Reverse(remat=False)`` and checkpointed blocks
  ``Reverse(checkpoint=True)``, and of the default and the reverse pass with respect to every
  parameter of the loop (batch 1 and 64) and to a few sets of parameters (batch 1); in the
  sampled mode (Dormand-Prince, Ts = dt), its default (the reverse pass) against forward
  sensitivities asked for (``SAMPLED_CASES``: the plant's 9 parameters at batch 1, θ and four
  gains at batch 64).

Scenario-steps per second = batch × steps / wall time (best of ``--repeats``); it does not depend
on the horizon, so the slow baselines run shorter horizons (stated in the table).

Usage: ``python benchmarks/bench_simulate.py --out DIR [--quick] [--vector-width 512]
[--xla-default]``; writes
``DIR/bench_simulate.json`` and prints a markdown table.
"""

from __future__ import annotations

import os
import sys

from piezojax._xla.flags import use_small_loops  # imports JAX; XLA reads its flags later


def _xla_flags(argv) -> str:
    """The user's XLA_FLAGS plus two CPU devices and, with ``--vector-width 512`` on the command
    line, ``--xla_cpu_prefer_vector_width=512`` (XLA:CPU prefers 256-bit vectors by default).
    Set before JAX starts its backend, so it applies to the whole run; so do XLA:CPU's
    small-loop kernels, which the run turns on as the CLI does unless ``--xla-default``."""
    flags = os.environ.get("XLA_FLAGS", "")
    extra = ["--xla_force_host_platform_device_count=2"]
    if "--vector-width" in argv:
        i = argv.index("--vector-width")
        width = argv[i + 1] if i + 1 < len(argv) else ""
        if width not in ("256", "512"):
            raise SystemExit(f"--vector-width must be 256 or 512, got {width!r}")
        extra.append(f"--xla_cpu_prefer_vector_width={width}")
    for flag in extra:
        if flag.split("=")[0] not in flags:
            flags += " " + flag
    return flags.strip()


os.environ["XLA_FLAGS"] = _xla_flags(sys.argv)
if "--xla-default" not in sys.argv:
    use_small_loops()

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import datetime  # noqa: E402
import functools  # noqa: E402
import pathlib  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import numpy_reference as npref  # noqa: E402

import piezojax as pj  # noqa: E402
from piezojax.gradients import Auto, ForwardSensitivity, Reverse  # noqa: E402
from piezojax.io import write_json  # noqa: E402
from piezojax.models.controllers import NOMINAL_GAINS  # noqa: E402
from piezojax.models.params import PHYSICAL_NAMES, TABLE_I  # noqa: E402
from piezojax.sim.run import online_metrics  # noqa: E402

PERTURBED = ("d_p", "p", "k_ob", "A", "B", "Gamma")
BLF_GAINS = ("l", "k1", "k2", "L1", "M1", "L2", "M2")
METRIC_KEYS = ("ise", "iae", "max_abs_e", "u_min", "u_max", "barrier_held", "finite")
PATHS = {"trajectory": "simulate + trajectory_metrics", "online": "sweep.online_metrics"}
AUTO = Auto()


def perturbed_plants(batch: int, seed: int = 0, spread: float = 0.1) -> dict[str, np.ndarray]:
    """Physical parameters of set 1 with ``PERTURBED`` scaled by U(1 - spread, 1 + spread)."""
    rng = np.random.default_rng(seed)
    nominal = TABLE_I[1]
    out = {k: np.full(batch, v, dtype=float) for k, v in nominal.items()}
    for k in PERTURBED:
        out[k] = nominal[k] * rng.uniform(1 - spread, 1 + spread, batch)
    if batch == 1:  # batch 1 is the nominal scenario (checked against the published curves)
        out = {k: np.full(1, v, dtype=float) for k, v in nominal.items()}
    return out


def best_times(fns, repeats: int) -> list[float]:
    """The best of ``repeats`` wall times of each function, the calls interleaved (f, g, f, g,
    ...) so that a slow spell of the machine falls on all of them alike: the ratios this
    benchmark reports are taken between such pairs."""
    best = [np.inf] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def best_time(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


class JaxBench:
    """The jitted batched simulation for one dtype: ``run(plant) -> metrics`` per scenario."""

    def __init__(self, t_end: float, dtype, gradient=AUTO, **settings):
        self.dtype = dtype
        self.settings = pj.SimSettings(t_end=t_end, save=("t", "e", "u"), **settings)
        self.gradient = gradient
        self.model = pj.parameter_set(1, dtype=dtype)
        self.scenario = pj.Scenario.create(
            pj.Squdel.create(dtype=dtype), pj.PaperDisturbance.create(1.0, dtype=dtype), dtype=dtype
        )
        self.gains = pj.ControllerGains.create(dtype=dtype)
        self.observer = pj.ObserverGains.create(dtype=dtype)
        self.run = jax.jit(self._run)
        self.run_online = jax.jit(self._run_online)

    def params(self, plant, gains=None, model=None, observer=None):
        return pj.LoopParams.create(
            plant, model=model or self.model, observer=observer or self.observer,
            controller=gains or self.gains,
        )  # fmt: skip

    def _metrics(self, plant, gains=None, model=None, observer=None):
        params = self.params(plant, gains, model, observer)
        traj = pj.simulate(params, self.scenario, self.settings, check=False,
                           gradient=self.gradient)  # fmt: skip
        m = pj.trajectory_metrics(traj, self.gains.l)
        return {k: m[k] for k in METRIC_KEYS}

    def _run(self, plant):
        return jax.vmap(self._metrics)(plant)

    def _run_online(self, plant):
        """The same metrics accumulated in the scan's carry (``online_metrics``, the path
        ``piezojax sweep`` runs), no trajectory stored."""

        def one(p):
            m = online_metrics(self.params(p), self.scenario, self.settings,
                               gradient=self.gradient)  # fmt: skip
            return {k: m[k] for k in METRIC_KEYS}

        return jax.vmap(one)(plant)

    def plant(self, physical: dict[str, np.ndarray], device=None, sharding=None):
        leaves = {k: jnp.asarray(v, dtype=self.dtype) for k, v in physical.items()}
        plant = pj.PlantParams(**leaves)
        return jax.device_put(plant, sharding if sharding is not None else device)

    def ise_loss(self, plant, k12):
        """Summed ISE of the batch as a function of the controller gains (k1, k2)."""
        gains = dataclasses.replace(self.gains, k1=k12[0], k2=k12[1])
        return jnp.sum(jax.vmap(lambda p: self._metrics(p, gains)["ise"])(plant))

    def ise_of(self, plant, theta, names):
        """Summed ISE of the batch as a function of the parameters ``names`` ((group, field)
        pairs, group one of plant, model, observer, controller), set to ``theta``."""

        def one(p):
            g = dict(plant=p, model=self.model, observer=self.observer, controller=self.gains)
            for (group, field), x in zip(names, theta, strict=True):
                g[group] = dataclasses.replace(g[group], **{field: x})
            return self._metrics(g["plant"], g["controller"], g["model"], g["observer"])["ise"]

        return jnp.sum(jax.vmap(one)(plant))

    def ise_every(self, plant, model, observer, gains):
        """Summed ISE of the batch as a function of every parameter of the loop."""
        return jnp.sum(jax.vmap(lambda p: self._metrics(p, gains, model, observer)["ise"])(plant))


def bench_jax(t_end, batches, repeats, rows, log):
    """piezojax rows: float64 and float32, 1 device and 2 sharded devices."""
    devices = jax.devices()
    mesh = Mesh(np.array(devices[:2]), ("batch",)) if len(devices) >= 2 else None
    compile_info = {}
    for dtype in (jnp.float64, jnp.float32):
        bench = JaxBench(t_end, dtype)
        name = jnp.dtype(dtype).name
        for B in batches:
            phys = perturbed_plants(B)
            places = [("1 device", 1, dict(device=devices[0]))]
            if mesh is not None and B % 2 == 0:
                sh = NamedSharding(mesh, PartitionSpec("batch"))
                places.append(("2 devices (sharded)", 2, dict(sharding=sh)))
            paths = ("trajectory", "online") if name == "float64" else ("trajectory",)
            variants = [(lab if path == "trajectory" else f"{lab}, online metrics", ndev, where,
                         path) for path in paths for lab, ndev, where in places]  # fmt: skip
            for label, ndev, where, path in variants:
                plant = bench.plant(phys, **where)
                fn = bench.run if path == "trajectory" else bench.run_online
                t0 = time.perf_counter()
                compiled = fn.lower(plant).compile()
                t_compile = time.perf_counter() - t0
                out = jax.block_until_ready(compiled(plant))
                dt = best_time(lambda c=compiled, p=plant: c(p), repeats)
                steps = B * bench.settings.n_steps
                row = dict(impl="piezojax", variant=label, path=PATHS[path], dtype=name,
                           devices=ndev, batch=B, t_end=t_end, seconds=dt, steps_per_s=steps / dt,
                           compile_s=t_compile,
                           finite=int(np.sum(np.asarray(out["finite"]))),
                           barrier_held=int(np.sum(np.asarray(out["barrier_held"]))),
                           mean_ise=float(np.mean(np.asarray(out["ise"]))))  # fmt: skip
                rows.append(row)
                log(f"  piezojax {name} {label} B={B}: {steps / dt:.3e} steps/s "
                    f"(compile {t_compile:.2f} s)")  # fmt: skip
                if ndev == 1 and name == "float64" and path == "trajectory":
                    compile_info[f"batch_{B}"] = t_compile
    return compile_info


def bench_first_call(t_end, log):
    """Wall time of the very first ``simulate`` call (trace + compile + run), batch 1, float64,
    against the steady-state run, in a fresh jit (new settings object, so no cache hit)."""
    params = pj.LoopParams.create(pj.parameter_set(1))
    scenario = pj.Scenario.create(pj.Squdel.create(), pj.PaperDisturbance.create(1.0))
    settings = pj.SimSettings(t_end=t_end, clip=100.0 + 1e-9)  # a distinct cache key
    t0 = time.perf_counter()
    jax.block_until_ready(pj.simulate(params, scenario, settings).signals)
    first = time.perf_counter() - t0
    steady = best_time(lambda: pj.simulate(params, scenario, settings).signals, 3)
    log(f"  first simulate call {first:.2f} s, steady {steady * 1e3:.1f} ms")
    return dict(first_call_s=first, steady_s=steady, t_end=t_end, save="all signals")


GRAD_VARIANTS = {  # label: the gradient strategy
    # forward sensitivities for <= 4 scalars (k1, k2 are 2) or scalars x batch within the width
    "default": AUTO,
    "reverse pass": Reverse(),  # each step rematerialised
    "stored residuals": Reverse(remat=False),
    "checkpoint": Reverse(checkpoint=True),  # reverse pass + blocks of sqrt(N) steps
}


GRAD_SUBSETS = {  # label: the parameters of a batch-1 gradient, (group, field) pairs
    "theta": [("observer", "theta")],
    "tuning gains k1 k2 L1 M1 L2 M2 theta": [("controller", n) for n in
                                             ("k1", "k2", "L1", "M1", "L2", "M2")]
    + [("observer", "theta")],
    "the true plant's 9 physical parameters": [("plant", n) for n in PHYSICAL_NAMES],
}  # fmt: skip


def time_subset(bench, plant, groups, names, repeats) -> tuple[float, float]:
    """Best wall times of the summed ISE and of its value_and_grad w.r.t. the parameters
    ``names`` ((group, field) pairs, at their values in ``groups``), interleaved."""
    theta = jnp.array([getattr(groups[g], f) for g, f in names])
    loss = functools.partial(bench.ise_of, names=tuple(names))
    f, vg = jax.jit(loss), jax.jit(jax.value_and_grad(loss, 1))
    jax.block_until_ready((f(plant, theta), vg(plant, theta)))
    t_f, t_g = best_times([lambda: f(plant, theta), lambda: vg(plant, theta)], repeats)
    return t_f, t_g


SAMPLED_CASES = [  # label, (group, field) pairs, batch: the sampled mode's gradients
    ("the true plant's 9 physical parameters", GRAD_SUBSETS["the true plant's 9 physical parameters"], 1),
    ("theta", GRAD_SUBSETS["theta"], 64),
    ("k1 k2 L1 M1", [("controller", n) for n in ("k1", "k2", "L1", "M1")], 64),
]  # fmt: skip
SAMPLED_VARIANTS = {  # label: the gradient strategy in the sampled mode
    "default (the sampled mode's: reverse pass)": AUTO,
    "forward sensitivities": ForwardSensitivity(max_scalars=64),
}


def bench_grad_sampled(t_end, repeats, log, cases=SAMPLED_CASES):
    """value_and_grad of the summed ISE in the sampled mode (Dormand-Prince, Ts = dt) against
    its forward pass, by the mode's default (the reverse pass) and by forward sensitivities
    asked for, for each of ``cases`` (the parameters shared by the batch)."""
    out = []
    for (label, names, B), variant in [(c, v) for c in cases for v in SAMPLED_VARIANTS]:
        kw = dict(mode="sampled")
        bench = JaxBench(t_end, jnp.float64, gradient=SAMPLED_VARIANTS[variant], **kw)
        plant = bench.plant(perturbed_plants(B), device=jax.devices()[0])
        groups = dict(plant=jax.tree.map(lambda a: a[0], plant), model=bench.model,
                      observer=bench.observer, controller=bench.gains)  # fmt: skip
        t_f, t_g = time_subset(bench, plant, groups, names, repeats)
        out.append(dict(batch=B, variant=f"sampled mode, {variant}, {label}", settings=kw,
                        gradient=repr(SAMPLED_VARIANTS[variant]),
                        t_end=t_end, forward_s=t_f, value_and_grad_s=t_g, ratio=t_g / t_f,
                        n_gradient_entries=len(names)))  # fmt: skip
        log(f"  grad B={B} sampled mode, {variant}, {label} ({len(names)} numbers): forward "
            f"{t_f * 1e3:.1f} ms, value_and_grad {t_g * 1e3:.1f} ms, ratio {t_g / t_f:.2f}")  # fmt: skip
    return out


def grad_k12(t_end, B, variant, fwd, repeats, log) -> dict:
    """The row of value_and_grad of the summed ISE w.r.t. (k1, k2) at batch B for the settings
    ``GRAD_VARIANTS[variant]``, against the forward ``fwd`` and central differences."""
    bench = JaxBench(t_end, jnp.float64, gradient=GRAD_VARIANTS[variant])
    k12 = jnp.array([120.0, 100.0])
    vg = jax.jit(jax.value_and_grad(bench.ise_loss, argnums=1))
    plant = bench.plant(perturbed_plants(B), device=jax.devices()[0])
    jax.block_until_ready(fwd(plant, k12))
    value, grad = jax.block_until_ready(vg(plant, k12))
    t_f, t_g = best_times([lambda p=plant, k=k12: fwd(p, k),
                           lambda p=plant, k=k12, g=vg: g(p, k)], repeats)  # fmt: skip
    eps = 1e-4 * np.asarray(k12)
    fd = [(float(fwd(plant, k12.at[i].add(eps[i]))) - float(fwd(plant, k12.at[i].add(-eps[i]))))
          / (2 * eps[i]) for i in range(2)]  # fmt: skip
    log(f"  grad B={B} {variant}: forward {t_f * 1e3:.1f} ms, value_and_grad {t_g * 1e3:.1f} ms, "
        f"ratio {t_g / t_f:.2f}; grad {np.asarray(grad)} vs central FD {np.asarray(fd)}")  # fmt: skip
    return dict(batch=B, variant=variant, gradient=repr(GRAD_VARIANTS[variant]), t_end=t_end,
                forward_s=t_f, value_and_grad_s=t_g, ratio=t_g / t_f, loss=float(value),
                grad=np.asarray(grad).tolist(), grad_fd=fd)  # fmt: skip


def bench_grad_large(t_end, batch, repeats, log):
    """The (k1, k2) rows of ``bench_grad`` at a large batch (1024), default and reverse pass
    only (the default takes the forward sensitivities in chunks of ``sensitivity.CHUNK``)."""
    fwd = jax.jit(JaxBench(t_end, jnp.float64).ise_loss)
    return [grad_k12(t_end, batch, v, fwd, repeats, log) for v in ("default", "reverse pass")]


def bench_grad(t_end, batches, repeats, log):
    """Cost of value_and_grad of the (summed) ISE w.r.t. (k1, k2) relative to the forward ISE,
    for each variant of ``GRAD_VARIANTS`` (the forward is the same plain simulation), and of the
    default and the reverse pass w.r.t. every parameter of the loop (plant, model, observer,
    controller) and w.r.t. each set of ``GRAD_SUBSETS`` at batch 1. Each ratio divides by the
    forward pass of the same function with the same arguments traced (the parameters that are
    not differentiated are constants that XLA folds into the loop); the every-parameter rows
    also give the ratio to the (k1, k2) forward."""
    grad_repeats = max(repeats, 5)
    fwd = jax.jit(JaxBench(t_end, jnp.float64).ise_loss)
    out = [grad_k12(t_end, B, variant, fwd, grad_repeats, log)
           for B, variant in [(B, v) for v in GRAD_VARIANTS for B in batches]]  # fmt: skip
    every = jax.jit(JaxBench(t_end, jnp.float64).ise_every)
    for B, variant in [(B, v) for B in batches for v in ("default", "reverse pass")]:
        bench = JaxBench(t_end, jnp.float64, gradient=GRAD_VARIANTS[variant])
        vg = jax.jit(jax.value_and_grad(bench.ise_every, argnums=(0, 1, 2, 3)))
        plant = bench.plant(perturbed_plants(B), device=jax.devices()[0])
        args = (plant, bench.model, bench.observer, bench.gains)
        k12 = jnp.array([float(bench.gains.k1), float(bench.gains.k2)])
        value, grad = jax.block_until_ready(vg(*args))
        jax.block_until_ready((fwd(plant, k12), every(*args)))
        n_leaves = sum(leaf.size for leaf in jax.tree.leaves(grad))
        t_f, t_p, t_g = best_times([lambda a=args: every(*a), lambda p=plant, k=k12: fwd(p, k),
                                    lambda a=args, g=vg: g(*a)], grad_repeats)  # fmt: skip
        out.append(dict(batch=B, variant=f"{variant}, every parameter",
                        gradient=repr(GRAD_VARIANTS[variant]), t_end=t_end, forward_s=t_f,
                        value_and_grad_s=t_g, ratio=t_g / t_f, loss=float(value),
                        forward_k12_s=t_p, ratio_vs_k12_forward=t_g / t_p,
                        n_gradient_entries=n_leaves))  # fmt: skip
        log(f"  grad B={B} {variant}, every parameter ({n_leaves} numbers): forward "
            f"{t_f * 1e3:.1f} ms (every parameter traced; {t_p * 1e3:.1f} ms with only k1, k2), "
            f"value_and_grad {t_g * 1e3:.1f} ms, ratio {t_g / t_f:.2f} ({t_g / t_p:.2f})")  # fmt: skip
    plant = bench.plant(perturbed_plants(1), device=jax.devices()[0])
    groups = dict(plant=jax.tree.map(lambda a: a[0], plant), model=bench.model,
                  observer=bench.observer, controller=bench.gains)  # fmt: skip
    subsets = [
        (label, names, variant)
        for label, names in GRAD_SUBSETS.items()
        for variant in ("default", "reverse pass")
    ]
    for label, names, variant in subsets:
        bench = JaxBench(t_end, jnp.float64, gradient=GRAD_VARIANTS[variant])
        t_f, t_g = time_subset(bench, plant, groups, names, grad_repeats)
        out.append(dict(batch=1, variant=f"{variant}, {label}",
                        gradient=repr(GRAD_VARIANTS[variant]),
                        t_end=t_end, forward_s=t_f, value_and_grad_s=t_g, ratio=t_g / t_f,
                        n_gradient_entries=len(names)))  # fmt: skip
        log(f"  grad B=1 {variant}, {label} ({len(names)} numbers): forward {t_f * 1e3:.1f} ms, "
            f"value_and_grad {t_g * 1e3:.1f} ms, ratio {t_g / t_f:.2f}")  # fmt: skip
    return out


def numpy_inputs(phys: dict[str, np.ndarray]):
    plant = npref.force_coefficients(phys)
    model = npref.force_coefficients({k: float(v) for k, v in TABLE_I[1].items()})
    o = pj.ObserverGains.create()
    K = npref.observer_gain(float(o.theta), float(o.l_o), float(o.k_o))
    gains = {k: float(v) for k, v in NOMINAL_GAINS.items() if k in BLF_GAINS}
    x0 = dict(f=1.5, h=2.0, f_hat=0.0, h_hat=0.0, delta_hat=0.0)
    return plant, model, K, gains, x0


def check_numpy(t_end, log):
    """max |Δ| of f, e, u between the NumPy loop and piezojax, nominal batch 1, float64."""
    traj = pj.simulate(
        pj.LoopParams.create(pj.parameter_set(1)),
        pj.Scenario.create(pj.Squdel.create(), pj.PaperDisturbance.create(1.0)),
        pj.SimSettings(t_end=t_end, save=("f", "e", "u")),
    )
    ref = npref.simulate_paper(*numpy_inputs(perturbed_plants(1)), t_end=t_end)
    diff = {k: float(np.max(np.abs(ref[k][:, 0] - np.asarray(traj[k])))) for k in ("f", "e", "u")}
    log(f"  NumPy vs piezojax (batch 1, {t_end} s): max|Δ| {diff}")
    if diff["f"] > 1e-10:
        raise SystemExit(f"NumPy reference disagrees with piezojax: {diff}")
    return dict(t_end=t_end, max_abs_diff=diff), traj


def bench_numpy(t_end, batches, repeats, rows, log):
    for B in batches:
        args = numpy_inputs(perturbed_plants(B))
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            npref.simulate_paper(*args, t_end=t_end, save=("e", "u"))
            best = min(best, time.perf_counter() - t0)
        steps = B * int(round(t_end / 1e-3))
        rows.append(dict(impl="numpy", variant="vectorised over batch", dtype="float64",
                         devices=1, batch=B, t_end=t_end, seconds=best,
                         steps_per_s=steps / best))  # fmt: skip
        log(f"  NumPy B={B}: {steps / best:.3e} steps/s")


def bench_scipy(t_end, rows, traj_ref, log):
    args = numpy_inputs(perturbed_plants(1))
    t0 = time.perf_counter()
    out = npref.simulate_paper_solve_ivp(*args, t_end=t_end, rtol=1e-6, atol=1e-9)
    sec = time.perf_counter() - t0
    n = int(round(t_end / 1e-3))
    diff = float(np.max(np.abs(out["f"] - np.asarray(traj_ref["f"])[: n + 1])))
    rows.append(dict(impl="scipy solve_ivp", dtype="float64", devices=1, batch=1, t_end=t_end,
                     variant="RK45 rtol=1e-6 atol=1e-9, one solve per 1 ms step, memories held",
                     seconds=sec, steps_per_s=n / sec, max_abs_df_vs_piezojax=diff))  # fmt: skip
    log(f"  solve_ivp: {n / sec:.3e} steps/s; max|Δf| vs fixed-step DOPRI5 {diff:.2e}")


def table(rows) -> str:
    lines = ["| implementation | variant | dtype | batch | horizon [s] | scenario-steps/s |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['impl']} | {r['variant']} | {r['dtype']} | {r['batch']} | "
                     f"{r['t_end']:g} | {r['steps_per_s']:.3e} |")  # fmt: skip
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--quick", action="store_true", help="small batches, short horizons (smoke)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--vector-width", choices=("256", "512"), default=None,
                    help="XLA:CPU's preferred SIMD width for the whole run (default: XLA's, 256)")  # fmt: skip
    ap.add_argument("--xla-default", action="store_true",
                    help="XLA's own small-loop threshold, not piezojax.use_small_loops()'s")  # fmt: skip
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    out_dir = pathlib.Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.quick:
        batches, t_jax, t_np, t_ivp, grad_b, reps = [1, 64, 256], 0.5, 0.2, 0.1, [1, 8], 2
    else:
        batches, t_jax, t_np, t_ivp, grad_b, reps = [1, 64, 1024, 4096], 10.0, 2.0, 2.0, [1, 64], 3
    reps = args.repeats or reps
    log = lambda s: print(s, flush=True)  # noqa: E731
    t_start = time.perf_counter()
    rows: list[dict] = []
    log("checking the NumPy loop against piezojax ...")
    check, traj_ref = check_numpy(t_jax if args.quick else 10.0, log)
    log("piezojax ...")
    compile_info = bench_jax(t_jax, batches, reps, rows, log)
    first = bench_first_call(t_jax, log)
    grads = bench_grad(t_jax, grad_b, reps, log)
    grads += bench_grad_large(t_jax, 300 if args.quick else 1024, reps, log)
    grads += bench_grad_sampled(t_jax, max(reps, 5), log,
                                [(lab, names, min(B, max(grad_b))) for lab, names, B in SAMPLED_CASES])  # fmt: skip
    log("NumPy ...")
    bench_numpy(t_np, batches, max(1, reps - 1), rows, log)
    log("solve_ivp ...")
    bench_scipy(t_ivp, rows, traj_ref, log)

    def rate(impl, B, dtype="float64", devices=1, path=PATHS["trajectory"]):
        for r in rows:
            key = (r["impl"], r["batch"], r["dtype"], r["devices"], r.get("path", path))
            if key == (impl, B, dtype, devices, path):
                return r["steps_per_s"]
        return None

    ref_b = 1024 if 1024 in batches else batches[-1]
    speedup = {}
    for dev in (1, 2):
        for tag, path in (("", PATHS["trajectory"]), ("_online", PATHS["online"])):
            j, n = rate("piezojax", ref_b, devices=dev, path=path), rate("numpy", ref_b)
            if j and n:
                speedup[f"{dev}_device{tag}"] = j / n
    targets = dict(
        batch=ref_b,
        speedup_vs_numpy=speedup,
        speedup_target_10x_met={k: v >= 10 for k, v in speedup.items()},
        grad_ratio={f"batch_{g['batch']}_{g['variant']}": g["ratio"] for g in grads},
        grad_target_4x_met={f"batch_{g['batch']}_{g['variant']}": g["ratio"] <= 4 for g in grads},
    )
    result = dict(
        machine=dict(
            cpu_count=os.cpu_count(), platform=platform.platform(), processor=platform.processor(),
            python=platform.python_version(), jax=jax.__version__, numpy=np.__version__,
            jax_devices=[str(d) for d in jax.devices()], xla_flags=os.environ.get("XLA_FLAGS"),
            date=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        ),  # fmt: skip
        scenario=dict(mode="paper", method="dopri5", dt=1e-3, t_end_jax=t_jax, t_end_numpy=t_np,
                      t_end_solve_ivp=t_ivp, perturbation="d_p p k_ob A B Gamma x U(0.9, 1.1), "
                      "seed 0; model nominal; batch 1 = nominal", quick=args.quick,
                      repeats=reps),  # fmt: skip
        rows=rows, numpy_check=check, compile_s=compile_info, first_call=first, grad=grads,
        targets=targets, total_wall_s=time.perf_counter() - t_start,
    )  # fmt: skip
    write_json(out_dir / "bench_simulate.json", result)
    log("\n" + table(rows))
    log(f"\nspeed-up over NumPy at batch {ref_b}: "
        + ", ".join(f"{k}: {v:.1f}x" for k, v in speedup.items()))  # fmt: skip
    log("grad/forward cost: " + ", ".join(
        f"batch {g['batch']} ({g['variant']}): {g['ratio']:.2f}" for g in grads))  # fmt: skip
    log(f"compile (batch 1, float64): {compile_info.get('batch_1', float('nan')):.2f} s; "
        f"first simulate call {first['first_call_s']:.2f} s")  # fmt: skip
    log(f"wrote {out_dir / 'bench_simulate.json'} in {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
