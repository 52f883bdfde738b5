"""Write docs/configuration.md, the configuration and command-line reference, from the code.

Every key, default and choice in the generated page comes from piezojax's own tables: the
module-level key tables of ``piezojax.config`` (``simulation._SIM_KEYS``,
``simulation._INITIAL_KEYS``, ``simulation.SIGNALS``, ``sweep._SWEEP_KEYS``, ``tune._TUNE_KEYS``,
``fit._MODEL_KEYS``, ...), the defaults of the dataclasses the keys fill (``SweepSpec``,
``TuneSpec``, ``Objective``, ``AttackSpec``, ``FitOptions``, ``ParamSpec``,
``DisturbanceFamily``, ...), the defaults a minimal configuration parses to, the fit models'
parameter specs (``piezojax.identify.models.MODELS``) and the CLI's registry of subcommands
(``piezojax.cli.common.SUBCOMMANDS``). Where a check lists its allowed keys only inline, the list
is read from the error the code raises for an unknown key, so it is still the code's list.

What is written here by hand is the one-line meaning of each key (``MEANING`` below). A key the
code has and this file does not describe, or the reverse, stops the generator with a message
naming it: the page cannot fall behind the code silently. ``tests/test_docs.py`` regenerates the
page in memory and compares it with the file.

Usage (from the repository root)::

    .venv/bin/python tools/gen_config_reference.py           # write docs/configuration.md
    .venv/bin/python tools/gen_config_reference.py --check   # exit 1 if the file is stale
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import importlib
import math
import pathlib
import re
import sys
from typing import Any

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "configuration.md"

# ------------------------------------------------------------------------------------------
# The meaning of every key (the only hand-written part). Units as in the model: s, mN, µm, V.

MEANING: dict[str, dict[str, str]] = {
    "plant": {
        "set": "Table I parameter set 1–4 ([model §1](model.md#1-plant)); named keys below "
        "override the set's values",
        "source": '`"table"` (the printed Table I) or `"file"` (the published parameter file: '
        "sets 2 and 3 differ, [§1](model.md#parameter-sets)); needs `set`",
        "fit": "path of a `fit.json` written by `piezojax fit` (relative to the config file's "
        "folder): its model is this plant. Beside a `force` fit give the gauges `d_p` "
        "(required) and `alpha1`, `c_ob` (default 1); beside a displacement-family fit `p`, "
        "`c_ob` and `k_ob` (required); no `set`, `source` or other key "
        "([identification](identification.md#a-fit-as-the-plant))",
        "alpha1": "α1, coefficient of ρ in the actuator equation (dimensionless)",
        "alpha2": "α2 [s], coefficient of ρ' (the actuator's time constant)",
        "d_p": "d_p [µm/V], static voltage-to-displacement gain",
        "p": "p [µm/mN], compliance of the actuator under the contact force",
        "c_ob": "c_ob [mN·s/µm], damping of the object",
        "k_ob": "k_ob [mN/µm], stiffness of the object",
        "A": "A, Bouc-Wen gain of u' in h' (dimensionless)",
        "B": "B [1/V], Bouc-Wen |u'| h coefficient (Lemma 5 needs B > |Γ|; B ≤ |Γ| warns)",
        "Gamma": "Γ [1/V], Bouc-Wen u' |h| coefficient",
    },
    "observer": {
        "theta": "θ [1/s], observer gain parameter ([§2](model.md#2-observer))",
        "l_o": "l_o, observer design constant",
        "k_o": "k_o, observer design constant (give `k_o` or `K3`, not both)",
        "K3": "K3 [1/s²], the third gain; sets k_o = K3/2 − θ³/(2 l_o)",
    },
    "controller": {
        "kind": "the law ([§3](model.md#3-controller)): `blf` output feedback (Theorem 3), "
        "`blf_full_state` (Theorem 2, true h, h', δ), `pi_ff`, `smc_ff`",
        "feedback": '`"measured"` uses the measured f in e and in a1 f (the published files); '
        '`"estimate"` uses f̂, as the letter\'s (36) is printed (erratum 5: diverges)',
        "l": "l [mN], barrier half-width: the guarantee is \\|e\\| < l",
        "k1": "k1, gain inside σ1: σ1((l² − e²) k1 e)",
        "k2": "k2, gain inside σ2: σ2(k2 e / (l² − e²))",
        "L1": "L1 [mN/s], linear range of σ1 (> 0)",
        "M1": "M1 [mN/s], asymptote parameter of σ1 (> L1)",
        "L2": "L2 [mN/s], linear range of σ2 (> 0)",
        "M2": "M2 [mN/s], asymptote parameter of σ2 (> L2)",
        "k_p": "k_p [1/s], proportional gain of PI+FF",
        "k_i": "k_i [1/s²], integral gain of PI+FF",
        "beta": "β̄ [mN/s], switching gain of SMC+FF",
        "alpha": "ᾱ [1/s], weight of ∫e in the SMC+FF sliding surface",
        "sign_eps": "ε [mN]: > 0 smooths the SMC sign to tanh(s/ε); 0 is the exact sign",
    },
    "initial": {
        "f": "f(0) [mN], the plant's initial force",
        "h": "h(0), the plant's initial hysteresis state",
        "f_hat": "f̂(0) [mN], observer",
        "h_hat": "ĥ(0), observer",
        "delta_hat": "δ̂(0) [mN/s], observer",
        "allow_outside_barrier": "run a barrier law whose e(0) lies outside (−l, l) "
        "(refused otherwise: Assumption 4)",
    },
    "simulation": {
        "t_end": "horizon [s]",
        "dt": "integration step [s]",
        "mode": '`"paper"` (the published loop, artefacts included) or `"sampled"` (the clean '
        "digital controller); see [loop modes](model.md#loop-modes)",
        "method": "fixed-step Runge–Kutta scheme",
        "Ts": "controller period of the sampled mode [s], a multiple of `dt` (unset: `dt`)",
        "dtype": '`"float64"` or `"float32"` (the CLI enables float64 for a float64 config)',
        "clip": "the published ±clip on h' and the observer's rates (paper mode)",
        "measurement": '`"continuous"` (the observer and ∫e see the measured force at every '
        'solver stage) or `"held"` (what firmware sees, [SPEC §5](simulation.md#the-digital-'
        "controller-what-firmware-sees)): the controller reads y(t_k), f^d(t_k), f^d'(t_k) "
        "once per period and integrates its observer, ∫e and u with them held; needs "
        '`mode = "sampled"` and a law other than `blf_full_state`',
        "checkpoint": "gradients by the reverse pass with checkpointed blocks of ⌈√N⌉ steps "
        "(long horizons: memory O(√N), one more forward pass; `Reverse(checkpoint=True)`)",
        "remat_step": "reverse mode recomputes each step from its start state instead of "
        "storing its intermediate values (`Reverse(remat=...)`)",
        "forward_sensitivity_max": "gradients w.r.t. at most this many scalars use forward "
        "sensitivities (unset: 4 in the paper mode, 0 in the sampled mode; "
        "`ForwardSensitivity(max_scalars=...)`, [performance](performance.md#gradients))",
        "forward_sensitivity_width": "more scalars too while scalars × batch ≤ this width "
        "(unset: 128 in the paper mode, 8 with the small-loop kernels, 0 in the sampled mode; "
        "`ForwardSensitivity(width=...)`)",
    },
    "signal": {
        "squdel": "the letter's square-wave approximation cos(ωt)/√(κ² sin²(ωt) + cos²(ωt)), "
        "times `amplitude`, plus `offset` [mN]",
        "constant": "a constant `level`",
        "step": "`initial` before `time` [s], `final` after",
        "sines": "`offset` + Σ amplitudes·sin(omegas·t + phases) (lists of equal length; "
        "omegas in rad/s)",
        "paper": "the letter's disturbance G [2 cos t + 1 + 2Π(t − 6) − 2Π(t − 7)] with "
        "G = `gain` ([§4](model.md#4-scenario))",
        "none": "no disturbance (δ = 0)",
    },
    "sweep": {
        "seed": "seed of every draw (scenario i uses fold_in(PRNGKey(seed), i % draws))",
        "draws": "random draws per grid cell (the same draws in every cell)",
        "chunk": "scenarios per compiled chunk (unset: from `memory_mb`)",
        "memory_mb": "memory budget of one chunk [MiB]",
        "beta": "sharpness of the smooth maximum of \\|e\\|/l (`soft_max_ratio`)",
        "block": "steps per block of hoisted signals (must divide the number of steps; unset: "
        "the largest divisor ≤ 100)",
        "axis": "`[[sweep.axis]]` tables, at most two: a grid, every combination swept",
        "scenarios": "`[sweep.scenarios]`: the scenario distribution (below)",
    },
    "axis": {
        "name": "what the axis sets, `section.key` (names below)",
        "values": "the values, a non-empty list of numbers",
        "start": "first value (with `stop`, `num`; instead of `values`)",
        "stop": "last value",
        "num": "number of values",
        "log": "geometric instead of linear spacing (start, stop > 0)",
    },
    "grid": {
        "plant": "the true plant's parameters, or its Table I `set`",
        "model": "the parameters the observer and controller assume, or their `set`",
        "params": "`set`: plant and model together (the letter's Figure 7)",
        "observer": "observer gains",
        "controller": "controller gains",
        "disturbance": "a scalar of the disturbance (the configured one's fields when "
        '`family = "fixed"`)',
        "initial": "initial state",
        "noise": "measurement noise std [mN]",
        "sensor": "sensor delay in sample periods (integers ≥ 0)",
    },
    "scenarios": {
        "noise_std": "std of the measurement noise on f [mN]",
        "initial_error": "ε: e(0) ~ U(−εl, εl) (f(0) = f^d(0) + e(0)); or `[a, b]`: "
        "U(al, bl); unset: the configured f(0)",
        "delay_max": "sensor delay drawn uniformly in 0…delay_max sample periods",
        "disturbance": "`[….disturbance]`: the disturbance family (below)",
        "plant": "`[….plant]`: the true plant's uncertainty (below)",
    },
    "family": {
        "family": '`"fixed"` (the configured [disturbance]), `"paper"`, `"sines"`, '
        '`"pulses"`, `"noise"` or `"mixed"` (one of the four per scenario, by `weights`)',
        "gain": "range of the paper disturbance's gain G",
        "pulse_time": "range of the time of the paper disturbance's pulse pair [s]",
        "pulse_width": "range of the width of each pulse of the pair [s]",
        "n_sines": "number of sines (family `sines`)",
        "sine_amplitude": "range of each sine's amplitude [mN/s]",
        "sine_omega": "range of each sine's frequency [rad/s] (log-uniform)",
        "n_pulses": "number of random pulses or steps (family `pulses`)",
        "pulse_amplitude": "range of each pulse's amplitude [mN/s]",
        "random_pulse_width": "range of each random pulse's width [s]",
        "step_fraction": "fraction of the random pulses that are steps (to the end)",
        "noise_std": "std of band-limited noise (family `noise`) [mN/s]",
        "noise_cutoff": "cut-off of the band-limited noise [rad/s]",
        "n_noise": "number of random-phase sines making up the noise",
        "weights": "weights of paper, sines, pulses, noise in family `mixed`",
    },
    "uncertainty": {
        "uncertainty": "r: each parameter in `names` times 1 + r U(−1, 1) (0.2 = ±20 %)",
        "sets": "Table I sets drawn uniformly (empty: the configured plant)",
        "source": '`"table"` or `"file"` values for `sets`',
        "names": "the physical parameters that are perturbed (a fit's own plant: its own parameters, default all of them)",
        "model_follows_set": "observer and controller assume the drawn set (the Figure 7 "
        "way) instead of the configured model",
    },
    "tune": {
        "gains": "gains to tune (unset: the observer's and the law's; see below)",
        "seed": "seed of the scenario sets",
        "minibatch_seed": "seed of the minibatch order (unset: `seed`)",
        "iterations": "Adam steps",
        "batch": "training scenarios per step",
        "learning_rate": "Adam's learning rate on the unconstrained z",
        "schedule": "`constant`, `cosine` or `exponential` decay of the learning rate",
        "clip_norm": "clip the gradient's global norm",
        "eval_every": "steps between validations (the best validation gains are returned)",
        "aggregate": "`mean` or `cvar` (the mean of the worst `cvar_alpha` fraction)",
        "cvar_alpha": "the CVaR fraction",
        "checkpoint": "checkpoint the tuning loop's blocks (long horizons)",
        "chunk": "scenarios per compiled chunk of the evaluations",
        "margin": "relative distance kept from the feasibility boundaries",
        "sets": "`[tune.sets]`: set sizes",
        "box": "`[tune.box]`: `gain = [low, high]` per tuned gain (default [x0/10, 10 x0])",
        "objective": "`[tune.objective]`: the objective's weights",
        "scenarios": "`[tune.scenarios]`: the scenario distribution (as `[sweep.scenarios]`)",
        "random_search": "`[tune.random_search]`: the random-search comparison of "
        "`experiments/tune_paper.py`",
    },
    "sets": {
        "train": "training scenarios (minibatches are drawn from them)",
        "validation": "validation scenarios (choose the returned gains)",
        "test": "test scenarios (evaluated only before and after)",
    },
    "objective": {
        "ise": "weight of ISE/ISE₀",
        "effort": "weight of ∫v² dt / E₀",
        "voltage": "weight of the voltage-limit penalty",
        "u_limit": "the voltage limit [V]",
        "barrier": "weight of the barrier penalty −log(1 − s²)",
        "barrier_on": "r at which the barrier penalty starts (r = smooth max \\|e\\|/l)",
        "beta": "sharpness of the smooth maximum",
        "sign_eps": "smoothing of the SMC sign while training [mN]",
    },
    "random_search": {
        "seeds": "seeds of the random searches (a list of integers ≥ 0)",
        "budget_factor": "candidates as a multiple of the gradient run's simulations",
    },
    "attack": {
        "starts": "random starts, `vmap`-ed together",
        "iterations": "Adam steps per bound",
        "learning_rate": "Adam's learning rate on the raw knots",
        "spacing": "time between knots of the piecewise-linear δ(t) [s]",
        "rate_per_bound": "R/D: max\\|δ'\\| ≤ rate_per_bound · D [1/s]",
        "beta": "sharpness of the smooth maximum of \\|e\\|/l that is ascended",
        "on_top": "add the attacker's δ to the configured disturbance instead of replacing it",
        "seed": "seed of the starts",
        "bound": "first upper bracket D of the bisection [mN/s] (doubled until broken)",
        "bisection_steps": "bisection steps after bracketing",
        "max_doublings": "at most this many doublings of the bracket",
        "random_chunk": "random-search scenarios per compiled chunk",
        "soft_after": "the smooth maximum looks only at t ≥ soft_after [s] (past the initial "
        "transient)",
        "checkpoint": "checkpoint blocks of steps in each start's gradient (less memory)",
        "random_search": "also run random search with the same simulation budget",
    },
    "fit_model": {
        "name": "the model (the list below)",
        "method": "Runge–Kutta scheme of the free-run simulation",
        "substeps": "RK steps per sample interval",
        "sampling": "input between samples: `zoh`, `linear`, `fourier` (unset: the model's)",
        "dtype": '`"float64"` or `"float32"`',
    },
    "fit_data": {
        "file": "the record (relative to the config's folder; `--data` overrides it)",
        "time": "time column (default `time_s`)",
        "input": "input column (default per model, `NAME_UNIT`)",
        "output": "output column (default per model)",
        "time_unit": "unit of the time column (converted to s)",
        "input_unit": "unit of the input column (converted to the model's)",
        "output_unit": "unit of the output column (converted to the model's)",
        "t_start": "start of the fit window [s] (default: the record's start)",
        "t_end": "end of the fit window [s], exclusive (default: the record's end)",
        "warmup": "seconds at the window's start simulated but left out of the loss",
    },
    "fit_param": {
        "value": "initial guess (or the value, when fixed); `NAME = number` is short for it",
        "lower": "lower bound (`-inf` allowed)",
        "upper": "upper bound (`inf` allowed)",
        "fixed": "hold at `value`",
        "scale": "step of an unbounded parameter's unconstrained coordinate (unset: "
        "\\|value\\|, or 1 at 0)",
    },
    "fit_optimizer": {
        "warm_start_steps": "Adam steps before Levenberg–Marquardt",
        "learning_rate": "Adam's learning rate",
        "max_iterations": "Levenberg–Marquardt iterations at most",
        "starts": "starts, `vmap`-ed together (the first is the configured guess)",
        "spread": "std of the random perturbation of the other starts (unconstrained z)",
        "seed": "seed of the perturbations",
        "ftol": "relative cost tolerance",
        "xtol": "relative step tolerance",
        "gtol": "gradient tolerance",
        "correlation_warning": "warn when two parameters correlate beyond this",
        "progress": "progress bar",
        "chunk": "Adam steps per compiled call (between progress updates)",
    },
    "compare": {
        "configs": "fit configurations, one per model (relative to this file)",
        "labels": "a table label per configuration",
        "test_start": "start of the held-out window [s]",
        "test_end": "end of the held-out window [s]",
        "data": "the record, for every model (`--data` overrides it)",
    },
}

PROBE = "__probe__"


class GeneratorError(RuntimeError):
    """The code and this generator disagree: the message says what to change."""


# ------------------------------------------------------------------------------------------
# Reading the code


def _allowed_from_error(call, what: str) -> tuple[str, ...]:
    """The keys a check lists when it meets the unknown key ``PROBE``: the code's own list
    where it is written inline rather than as a module-level table."""
    from piezojax.config.common import ConfigError

    try:
        call()
    except ConfigError as err:
        m = re.search(r"allowed(?: keys in \[[^\]]*\])?: (.*)$", str(err))
        if m is None:
            raise GeneratorError(f"{what}: cannot read the allowed keys from {err}") from None
        return tuple(k.strip() for k in m.group(1).split(","))
    raise GeneratorError(f"{what}: an unknown key was accepted")


def _fields(cls) -> dict[str, Any]:
    """Field name -> default of a dataclass (``None`` where a field has no default)."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
        else:
            out[f.name] = None
    return out


def _minimal() -> dict:
    """The smallest simulate configuration the code accepts (the defaults are read from it)."""
    return {
        "plant": {"set": 1},
        "reference": {"kind": "squdel", "omega": 1.0, "kappa": 0.09},
        "disturbance": {"kind": "paper", "gain": 1.0},
        "simulation": {"t_end": 1.0},
    }


@contextlib.contextmanager
def _x64():
    """float64 while the minimal configurations are parsed (their default dtype), restored."""
    import jax

    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", previous)


def _with(raw: dict, section: str, table: dict) -> dict:
    out = dict(raw)
    out[section] = table
    return out


def _check_described(group: str, keys) -> None:
    described = MEANING[group]
    missing = [k for k in keys if k not in described]
    extra = [k for k in described if k not in keys]
    if missing or extra:
        raise GeneratorError(
            f"tools/gen_config_reference.py is out of step with the code in group '{group}': "
            + (f"describe {', '.join(missing)} in MEANING; " if missing else "")
            + (
                f"drop {', '.join(extra)} from MEANING (the code no longer has them)"
                if extra
                else ""
            )
        )


# ------------------------------------------------------------------------------------------
# Formatting


def fmt(value: Any) -> str:
    """A default as TOML would write it (``–`` where there is none, or where the key is a
    table of its own, documented in its own table)."""
    if value is None or (dataclasses.is_dataclass(value) and not isinstance(value, type)):
        return "–"
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, float):
        if math.isinf(value):
            return "`inf`" if value > 0 else "`-inf`"
        return f"`{value:.8g}`"
    if isinstance(value, int):
        return f"`{value}`"
    if isinstance(value, (tuple, list)):
        return "`[" + ", ".join(fmt(v).strip("`") for v in value) + "]`"
    try:  # a 0-d array
        return fmt(float(value))
    except (TypeError, ValueError):
        return f"`{value}`"


def _cell(text: Any) -> str:
    """A table cell: every ``|`` not already escaped is escaped (it would split the cell)."""
    return re.sub(r"(?<!\\)\|", r"\\|", str(text))


def table(rows, header=("key", "default", "meaning")) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_cell(c) for c in r) + " |" for r in rows]
    return lines + [""]


def key_rows(group: str, keys, defaults: dict) -> list[tuple[str, str, str]]:
    _check_described(group, keys)
    return [(f"`{k}`", fmt(defaults.get(k)), MEANING[group][k]) for k in keys]


def choices(values) -> str:
    return ", ".join(f"`{v}`" for v in values)


# ------------------------------------------------------------------------------------------
# Sections of the page


def simulate_sections() -> list[str]:
    from piezojax.config import simulation as C
    from piezojax.models.controllers import CONTROLLER_KINDS, FEEDBACKS, GAIN_NAMES, NOMINAL_GAINS
    from piezojax.models.observer import observer_gain
    from piezojax.models.params import PHYSICAL_NAMES
    from piezojax.sim.integrate import TABLEAUX
    from piezojax.sim.settings import MODES, WIRINGS

    base = _minimal()
    with _x64():
        cfg = C.parse_config(base)
        obs = cfg.params.observer
        observer_defaults = dict(theta=float(obs.theta), l_o=float(obs.l_o), k_o=float(obs.k_o),
                                 K3=float(observer_gain(obs)[2]))  # fmt: skip
        ctl = cfg.params.controller
        probe = {s: _allowed_from_error(lambda s=s: C.parse_config(_with(base, s, {PROBE: 1})), s)
                 for s in ("plant", "model", "observer", "controller")}  # fmt: skip
    if set(probe["plant"]) != {"set", "source", "fit", *PHYSICAL_NAMES}:
        raise GeneratorError(f"[plant] keys changed: {probe['plant']}")
    if probe["model"] != probe["plant"]:
        raise GeneratorError("[model] no longer takes the keys of [plant]")
    if set(probe["controller"]) != {"kind", "feedback", *GAIN_NAMES}:
        raise GeneratorError(f"[controller] keys changed: {probe['controller']}")
    controller_defaults = dict(NOMINAL_GAINS, kind=ctl.kind, feedback=ctl.feedback)
    sim_defaults = dict(C._SIM_KEYS)
    out = ["## Simulate configurations", ""]
    out += [
        "A simulate configuration (`piezojax simulate CONFIG.toml`; also the base of a sweep, "
        "tuning or attack configuration) has the sections "
        + choices(C.SECTIONS)
        + ". `[plant]`, `[reference]` and `[disturbance]` are required. An unknown section or "
        "key, a missing required key, a value of the wrong type or outside its domain is an "
        "error that names the key. Ready examples: `configs/paper.toml` (the letter's nominal "
        "run) and the other files of `configs/`.",
        "",
        "### `[plant]` (required) and `[model]`",
        "",
        "`[plant]` is the true plant. Give `set` (then any named key overrides that set's "
        "value), all nine physical parameters, or the `fit` of an actuator with its gauges. "
        "`[model]` takes the same keys and is what "
        "the observer and controller assume (default: equal to `[plant]`; named keys without "
        "`set` override the plant's values). Every parameter must be finite; α1, α2, d_p, "
        "c_ob, k_ob, A > 0; p, B ≥ 0 ([model §1](model.md#1-plant)).",
        "",
    ]
    out += table(key_rows("plant", probe["plant"], {"source": "table"}))
    out += ["### `[observer]`", ""]
    out += table(key_rows("observer", probe["observer"], observer_defaults))
    out += [
        "Observer gains whose error dynamics are not Hurwitz (θ ≤ ∛(k_o l_o)/2) are an error; "
        "S not positive definite (l_o ≥ θ³/k_o) is a warning ([§2](model.md#2-observer)).",
        "",
        "### `[controller]`",
        "",
    ]
    out += table(key_rows("controller", probe["controller"], controller_defaults))
    out += [
        f"`kind` is one of {choices(CONTROLLER_KINDS)}; `feedback` one of {choices(FEEDBACKS)}. "
        "Gains are ≥ 0, `l`, `L1`, `L2` > 0, `M1 > L1`, `M2 > L2`. A barrier law whose e(0) "
        "is outside (−l, l) is refused unless `[initial] allow_outside_barrier = true`.",
        "",
        "### `[reference]` (required) and `[disturbance]` (required)",
        "",
        "Both are a `kind` and that kind's keys. The reference f^d(t) is in mN, the "
        "disturbance δ(t) in mN/s (it enters f' directly). "
        f"`[reference] kind`: {choices(C.REFERENCE_KINDS)}; "
        f"`[disturbance] kind`: {choices(C.DISTURBANCE_KINDS)}.",
        "",
    ]
    _check_described("signal", tuple(C.SIGNALS))
    rows = []
    for kind, (_cls, required, optional) in C.SIGNALS.items():
        opt = ", ".join(f"`{k}` = {fmt(v)}" for k, v in optional.items()) or "–"
        rows.append((f"`{kind}`", ", ".join(f"`{k}`" for k in required) or "–", opt,
                     MEANING["signal"][kind]))  # fmt: skip
    out += table(rows, ("kind", "required keys", "optional keys (default)", "signal"))
    out += ["### `[initial]`", "", "The voltage starts at u(0) = 0.", ""]
    out += table(key_rows("initial", tuple(C._INITIAL_KEYS), C._INITIAL_KEYS))
    out += ["### `[simulation]`", ""]
    out += table(key_rows("simulation", tuple(sim_defaults), sim_defaults))
    out += [
        f"`mode` is one of {choices(MODES)}; `method` one of {choices(TABLEAUX)}. "
        "The paper mode's wiring of the controller's \"u\" input "
        f"({choices(WIRINGS)}, [§3](model.md#3-controller)) is a `SimSettings` field, "
        "`wiring`, set from Python; a configuration file runs the published wiring. "
        "`checkpoint`, `remat_step`, `forward_sensitivity_max` and "
        "`forward_sensitivity_width` build the configuration's gradient strategy "
        "(`Config.gradient`: `Auto()` when none is set), the `gradient=` argument of "
        "`simulate` ([performance](performance.md#gradients)).",
        "",
    ]
    return out


def scenario_sections(where: str) -> list[str]:
    from piezojax.config.scenarios import _FAMILY_KEYS, _PLANT_KEYS, distribution_from_table
    from piezojax.studies.scenarios import (
        FAMILIES,
        MIXED_FAMILIES,
        DisturbanceFamily,
        PlantUncertainty,
        ScenarioDistribution,
    )

    top = _allowed_from_error(lambda: distribution_from_table({PROBE: 1}, where), where)
    fam = _allowed_from_error(
        lambda: distribution_from_table({"disturbance": {PROBE: 1}}, where), f"{where}.disturbance"
    )
    if set(fam) != {"family", *_FAMILY_KEYS}:
        raise GeneratorError(f"{where}.disturbance keys changed: {fam}")
    fam = ("family", *[f.name for f in dataclasses.fields(DisturbanceFamily) if f.name != "kind"])
    dist_defaults = _fields(ScenarioDistribution)
    family_defaults = _fields(DisturbanceFamily)
    family_defaults["family"] = family_defaults.pop("kind")
    plant_defaults = _fields(PlantUncertainty)
    plant_defaults["uncertainty"] = plant_defaults.pop("relative")
    if set(plant_defaults) != set(_PLANT_KEYS):
        raise GeneratorError(f"PlantUncertainty's fields no longer match _PLANT_KEYS {_PLANT_KEYS}")
    out = [
        "### The scenario distribution: `[sweep.scenarios]`, `[tune.scenarios]`",
        "",
        "How each scenario differs from the configured one (`piezojax.ScenarioDistribution`). "
        "Scenario i of a seed is drawn from its own key, so results do not depend on chunks or "
        "devices.",
        "",
    ]
    out += table(key_rows("scenarios", top, dist_defaults))
    out += [
        "`[….scenarios.disturbance]` (`piezojax.DisturbanceFamily`; ranges are `[low, high]`, "
        f"uniform): `family` is one of {choices(FAMILIES)}; `mixed` draws one of "
        f"{choices(MIXED_FAMILIES)} per scenario.",
        "",
    ]
    out += table(key_rows("family", fam, family_defaults))
    out += ["`[….scenarios.plant]` (`piezojax.PlantUncertainty`):", ""]
    out += table(key_rows("uncertainty", _PLANT_KEYS, plant_defaults))
    return out


def sweep_sections() -> list[str]:
    from piezojax.config import simulation as C
    from piezojax.config import sweep as CS
    from piezojax.studies import grid as S
    from piezojax.studies.scenarios import ScenarioDistribution

    base = _minimal()
    sweep_defaults = _fields(S.SweepSpec)
    with _x64():
        axis = _allowed_from_error(
            lambda: CS.parse_sweep_config(_with(base, "sweep", {"axis": [{PROBE: 1}]})),
            "sweep.axis",
        )
        cfg = C.parse_config(base)
    dist = ScenarioDistribution()
    names = {}
    for section in S.GRID_SECTIONS:
        try:
            S.check_grid_name(f"{section}.{PROBE}", cfg.params, cfg.scenario, dist)
        except ValueError as err:
            msg = str(err)
        else:
            raise GeneratorError(f"grid section {section}: an unknown name was accepted")
        m = re.search(r"know (\(.*\))$", msg) or re.search(r"it has (.*)$", msg)
        if m is None:
            raise GeneratorError(f"grid section {section}: cannot read its names from {msg}")
        text = m.group(1)
        names[section] = ast.literal_eval(text) if text.startswith("(") else text.split(", ")
    _check_described("grid", S.GRID_SECTIONS)
    out = [
        "## Sweep configurations",
        "",
        "`piezojax sweep CONFIG.toml`: a simulate configuration plus `[sweep]` "
        "([sweeps](sweeps.md)).",
        "",
        "### `[sweep]`",
        "",
    ]
    out += table(key_rows("sweep", CS._SWEEP_KEYS, sweep_defaults))
    out += ["### `[[sweep.axis]]`", "", "Give `values`, or `start`, `stop` and `num`.", ""]
    out += table(key_rows("axis", axis, {"log": False}))
    out += [
        "Names an axis may set (`section.key`; `plant.set`, `model.set`, `params.set` take a "
        "Table I set 1–4):",
        "",
    ]
    out += table(
        [
            (f"`{s}`", ", ".join(f"`{k}`" for k in names[s]), MEANING["grid"][s])
            for s in S.GRID_SECTIONS
        ],  # fmt: skip
        ("section", "keys", "meaning"),
    )
    out += scenario_sections("sweep.scenarios")
    return out


def tune_sections() -> list[str]:
    # ``piezojax.tune`` is also the name of the public function: import the module by path
    T = importlib.import_module("piezojax.studies.tune")
    G = importlib.import_module("piezojax.studies.gains")
    O = importlib.import_module("piezojax.studies.objective")
    TC = importlib.import_module("piezojax.config.tune")

    spec_defaults = _fields(T.TuneSpec)
    spec_defaults["margin"] = _fields(G.GainMap)["margin"]
    set_defaults = dict(train=spec_defaults["n_train"], validation=spec_defaults["n_validation"],
                        test=spec_defaults["n_test"])  # fmt: skip
    objective = _fields(O.Objective)
    out = [
        "## Tuning configurations",
        "",
        "`piezojax tune CONFIG.toml`: a simulate configuration (its gains are where tuning "
        "starts) plus `[tune]` ([tuning](tuning.md)); `configs/tune_paper.toml` is a "
        "complete example.",
        "",
        "### `[tune]`",
        "",
    ]
    out += table(key_rows("tune", TC._TUNE_KEYS, spec_defaults))
    out += [
        f"Tunable gains, in the order the feasible map computes them: {choices(G.ORDER)}. "
        f"The observer's are {choices(G.OBSERVER_GAINS)}; the laws read: "
        + "; ".join(f"`{k}` {choices(v)}" for k, v in G.LAW_GAINS.items())
        + f". `schedule`: {choices(T.SCHEDULES)}; `aggregate`: {choices(T.AGGREGATES)}.",
        "",
        "### `[tune.sets]`",
        "",
    ]
    out += table(key_rows("sets", TC._SET_KEYS, set_defaults))
    out += ["### `[tune.objective]`", "", "`piezojax.Objective`.", ""]
    out += table(key_rows("objective", tuple(objective), objective))
    out += ["### `[tune.random_search]`", "", "Read by `experiments/tune_paper.py`.", ""]
    out += table(key_rows("random_search", TC._RANDOM_KEYS, {}))
    out += [
        "`[tune.scenarios]` takes the keys of the scenario distribution "
        "([above](#the-scenario-distribution-sweepscenarios-tunescenarios)).",
        "",
    ]
    return out


def attack_sections() -> list[str]:
    from piezojax.config.attack import parse_attack_config
    from piezojax.studies.attack import AttackSpec

    base = _minimal()
    keys = _allowed_from_error(
        lambda: parse_attack_config(_with(base, "attack", {PROBE: 1})), "attack"
    )
    defaults = _fields(AttackSpec)
    with _x64():  # random_search's default: what an empty [attack] parses to
        defaults["random_search"] = parse_attack_config(_with(base, "attack", {}))[2]
    out = [
        "## Attack configurations",
        "",
        "`piezojax attack CONFIG.toml`: a simulate configuration plus `[attack]` "
        "([attacks](attacks.md)); `configs/attack_paper.toml` is an example.",
        "",
        "### `[attack]`",
        "",
    ]
    return out + table(key_rows("attack", keys, defaults))


def fit_sections() -> list[str]:
    from piezojax.config import fit as F
    from piezojax.identify.model import INPUT_SAMPLINGS, FitOptions, ParamSpec
    from piezojax.identify.models import MODELS
    from piezojax.sim.integrate import TABLEAUX

    cfg = F.parse_fit_config({"model": {"name": "force"}})
    opts = _fields(FitOptions)
    model_defaults = dict(method=cfg.options.method, substeps=cfg.options.substeps,
                          sampling=None, dtype=cfg.dtype)  # fmt: skip
    data_defaults = dict(warmup=opts["warmup"], time_unit="s")
    param_defaults = {k: v for k, v in _fields(ParamSpec).items() if k not in ("name", "value")}
    out = [
        "## Fit configurations",
        "",
        "`piezojax fit CONFIG.toml`: sections `[model]`, `[data]`, `[params]`, `[optimizer]` "
        "([identification](identification.md)); `configs/fit_*.toml` are examples.",
        "",
        "### `[model]`",
        "",
    ]
    out += table(key_rows("fit_model", F._MODEL_KEYS, model_defaults))
    out += [
        f"`method`: {choices(TABLEAUX)}; `sampling`: {choices(INPUT_SAMPLINGS)}.",
        "",
        "### `[data]`",
        "",
    ]
    out += table(key_rows("fit_data", F._DATA_KEYS, data_defaults))
    out += [
        "### `[params.NAME]`",
        "",
        "Keys left out keep the model's default (the tables below).",
        "",
    ]
    out += table(key_rows("fit_param", F._PARAM_KEYS, param_defaults))
    out += [
        "### `[optimizer]`",
        "",
        "The fields of `piezojax.FitOptions` but `method`, `substeps`, `sampling` and "
        "`warmup` (which `[model]` and `[data]` set).",
        "",
    ]
    out += table(key_rows("fit_optimizer", F._OPT_KEYS, opts))
    out += ["### The models and their parameters", ""]
    out += [
        "`[model] name` is one of "
        + choices(MODELS)
        + ". Each model's parameters, with the defaults a configuration starts from "
        "(*initial state*: one value per record):",
        "",
    ]
    for name, m in MODELS.items():
        cols = F.DEFAULT_COLUMNS.get(name) or F.default_columns(m)
        out += [
            f"#### `{name}`",
            "",
            f"Input {m.input_name} [{m.input_unit}], output {m.output_name} [{m.output_unit}], "
            f"sampled `{m.input_sampling}`; default columns `{cols['time']}`, "
            f"`{cols['input']}`, `{cols['output']}`. Gauge: {m.gauge}.",
            "",
        ]
        rows = []
        for s in m.defaults:
            note = "initial state" if s.name in m.initial_names else ""
            rows.append((f"`{s.name}`", fmt(float(s.value)), fmt(float(s.lower)),
                         fmt(float(s.upper)), "yes" if s.fixed else "",
                         fmt(None if s.scale is None else float(s.scale)), note))  # fmt: skip
        out += table(rows, ("parameter", "value", "lower", "upper", "fixed", "scale", ""))
    return out


def compare_sections() -> list[str]:
    from piezojax.config.compare import _COMPARE_KEYS

    out = [
        "## Compare configurations",
        "",
        "`piezojax compare CONFIG.toml`: one `[compare]` table (or, instead of a compare "
        "file, a list of fit configurations on the command line).",
        "",
        "### `[compare]`",
        "",
    ]
    return out + table(key_rows("compare", _COMPARE_KEYS, {}))


def cli_sections() -> list[str]:
    from piezojax.cli import app  # noqa: F401  (registers every subcommand)
    from piezojax.cli import common as cli_common

    out = [
        "## Command line",
        "",
        "`piezojax COMMAND ...` (or `python -m piezojax`). Exit codes: "
        f"{cli_common.EXIT_OK} success, {cli_common.EXIT_DIVERGED} the run failed (a simulation diverged, a "
        f"fit did not converge), {cli_common.EXIT_USAGE} bad input (one line `piezojax: error: ...` "
        f"saying what is wrong and how to fix it), {cli_common.EXIT_INTERRUPTED} interrupted (Ctrl-C; "
        "no `--out` is left behind).",
        "",
        "Every command also takes `--no-compile-cache`: "
        + cli_common.NO_COMPILE_CACHE.kwargs["help"]
        .replace("$", "`$", 1)
        .replace("piezojax or", "piezojax` or", 1)
        + " ([performance](performance.md#reruns-the-compilation-cache)).",
        "",
    ]
    for name, sub in cli_common.SUBCOMMANDS.items():
        args = []
        for a in sub.arguments:
            kw = a.kwargs
            meta = kw.get("metavar")
            if a.flags[0].startswith("-"):
                flag = ", ".join(f"`{f} {meta}`" if meta else f"`{f}`" for f in a.flags)
            else:
                flag = f"`{meta or a.flags[0]}" + (
                    " ...`" if kw.get("nargs") in ("+", "*") else "`"
                )
            req = "required" if kw.get("required") or not a.flags[0].startswith("-") else ""
            args.append((flag, req, kw.get("help", "")))
        out += [f"### `piezojax {name}`", "", sub.help[0].upper() + sub.help[1:] + ".", ""]
        out += table(args, ("argument", "", "meaning"))
    return out


def render() -> str:
    """The page, from the code (raises ``GeneratorError`` where the two disagree)."""
    lines = [
        "# Configuration reference",
        "",
        "<!-- Generated by tools/gen_config_reference.py from the code's own tables of keys: "
        "do not edit by hand; run `.venv/bin/python tools/gen_config_reference.py`. -->",
        "",
        "Every key that piezojax reads from a TOML file, with its default and meaning, and "
        "every command-line argument. Units: time s, force mN, displacement µm, voltage V "
        "(rates per second). Symbols are those of the [model](model.md).",
        "",
    ]
    for part in (simulate_sections, sweep_sections, tune_sections, attack_sections,
                 fit_sections, compare_sections, cli_sections):  # fmt: skip
        lines += part()
    while lines and lines[-1] == "":
        lines.pop()
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the file is stale")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    try:
        text = render()
    except GeneratorError as err:
        print(f"gen_config_reference: error: {err}", file=sys.stderr)
        return 2
    if args.check:
        current = OUT.read_text(encoding="utf-8") if OUT.exists() else ""
        if current != text:
            print(f"{OUT.relative_to(ROOT)} is stale: run tools/gen_config_reference.py",
                  file=sys.stderr)  # fmt: skip
            return 1
        return 0
    OUT.write_text(text, encoding="utf-8")
    print(f"wrote {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
