"""Tuning configurations (TOML) for ``piezojax tune``: a simulate configuration plus ``[tune]``,
parsed into the base ``Config`` (whose gains are where tuning starts) and a
``studies.tune.TuneSpec``; and the simulate configuration of the tuned gains (``tuned.toml``).
Unknown keys and bad values raise ``ConfigError`` naming the key."""

from __future__ import annotations

import dataclasses
import pathlib

from piezojax import limits
from piezojax.config.common import ConfigError, check_keys, integer, number, read_toml
from piezojax.config.simulation import Config, split_config
from piezojax.config.sweep import scenario_distribution
from piezojax.sim.loop import LoopParams
from piezojax.studies.gains import LAW_GAINS, OBSERVER_GAINS, ORDER, GainMap, gain_of
from piezojax.studies.objective import Objective
from piezojax.studies.tune import TuneSpec, check_tune_size, e0_bound

_TUNE_KEYS = ("seed", "minibatch_seed", "gains", "iterations", "batch", "learning_rate",
              "schedule", "clip_norm", "eval_every", "aggregate", "cvar_alpha", "checkpoint",
              "chunk", "margin", "sets", "box", "objective", "scenarios", "random_search")  # fmt: skip
_SET_KEYS = ("train", "validation", "test")
_RANDOM_KEYS = ("seeds", "budget_factor")


def parse_tune_config(raw: dict, base: pathlib.Path | None = None) -> tuple[Config, TuneSpec, dict]:
    """Split a tuning configuration into the base ``Config`` (every section but ``[tune]``:
    a complete simulate configuration, whose gains are where tuning starts) and a
    ``TuneSpec``::

        [tune]
        gains = ["k1", "k2", "L1", "M1", "L2", "M2", "theta", "l_o", "k_o"]
        seed = 0                  # the scenario sets (and the minibatch order)
        iterations = 100
        batch = 16                # scenarios per gradient step
        learning_rate = 0.1       # Adam on the unconstrained z
        schedule = "cosine"       # constant | cosine | exponential
        clip_norm = 1.0
        eval_every = 5            # validation every n steps; the best validation gains win
        aggregate = "mean"        # or "cvar" (mean of the worst cvar_alpha fraction)
        [tune.sets]
        train = 64
        validation = 32
        test = 128
        [tune.box]                # (low, high) per tuned gain; default [x0/10, 10 x0]
        k1 = [10.0, 3000.0]
        [tune.objective]          # studies.objective.Objective
        effort = 0.1
        [tune.scenarios]          # config.sweep.scenario_distribution (a fit's plant too)
        ...
        [tune.random_search]      # used by experiments: seeds and budget multiple
        seeds = [0, 1, 2]

    Returns ``(config, spec, extras)`` with ``extras`` the ``random_search`` table. ``base``:
    the folder that relative ``fit`` paths start from (the configuration file's).
    """
    config, tt = split_config(raw, "tune", _TUNE_KEYS, "a tuning config", base)
    dist = scenario_distribution(tt.get("scenarios", {}), "tune.scenarios", config.params.plant)
    kind = config.params.controller.kind
    names = tt.get("gains", [*OBSERVER_GAINS, *LAW_GAINS[kind]])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"'tune.gains' must be a list of gain names, got {names!r}")
    for n in names:
        if n not in ORDER:
            raise ConfigError(f"'tune.gains': unknown gain {n!r}; tunable: {', '.join(ORDER)}")
        if n not in OBSERVER_GAINS and n not in LAW_GAINS[kind]:
            raise ConfigError(
                f"'tune.gains': {n} is not read by the {kind} law (it reads "
                f"{', '.join(LAW_GAINS[kind])} and the observer's theta, l_o, k_o)"
            )
    box_t = dict(tt.get("box", {}))
    for k in box_t:
        if k not in names:
            raise ConfigError(f"'tune.box.{k}': {k} is not in tune.gains")
    box = []
    for n in names:
        x0 = float(gain_of(config.params, n))
        b = box_t.get(n, [x0 / 10.0, x0 * 10.0])
        if not (
            isinstance(b, list) and len(b) == 2 and all(isinstance(v, (int, float)) for v in b)
        ):
            raise ConfigError(f"'tune.box.{n}' must be a [low, high] pair, got {b!r}")
        box.append((float(b[0]), float(b[1])))
    sets = dict(check_keys("tune.sets", tt.get("sets", {}), _SET_KEYS))
    for k in sets:
        integer("tune.sets", k, sets[k], 1)
    for k, low in (("seed", 0), ("minibatch_seed", 0), ("iterations", 1), ("batch", 1),
                   ("eval_every", 1), ("chunk", 1)):  # fmt: skip
        if k in tt:
            integer("tune", k, tt[k], low)
    fields = sorted(f.name for f in dataclasses.fields(Objective))
    ob = dict(check_keys("tune.objective", tt.get("objective", {}), fields))
    rs = dict(check_keys("tune.random_search", tt.get("random_search", {}), _RANDOM_KEYS))
    # seeds of NumPy generators (>= 0), and the random budget as a multiple of the gradient
    # run's simulations (> 0: a zero budget compares with nothing)
    if "seeds" in rs:
        seeds = rs["seeds"]
        if not isinstance(seeds, list) or not seeds:
            raise ConfigError(f"'tune.random_search.seeds' must be a non-empty list of integers "
                              f">= 0, got {seeds!r}")  # fmt: skip
        for v in seeds:
            integer("tune.random_search", "seeds", v, 0)
    if "budget_factor" in rs:
        number("tune.random_search", "budget_factor", rs["budget_factor"], positive=True)
    try:
        gm = GainMap(tuple(names), tuple(box), e0_bound(dist, config.params, config.scenario),
                     float(tt.get("margin", 1e-3)))  # fmt: skip
        objective = Objective(**{k: float(v) for k, v in ob.items()})
        opts = {k: tt[k] for k in ("seed", "minibatch_seed", "iterations", "batch",
                                   "learning_rate", "schedule", "clip_norm", "eval_every",
                                   "aggregate", "cvar_alpha", "checkpoint", "chunk") if k in tt}  # fmt: skip
        spec = TuneSpec(gains=gm, distribution=dist, objective=objective,
                        n_train=sets.get("train", 64), n_validation=sets.get("validation", 32),
                        n_test=sets.get("test", 128), **opts)  # fmt: skip
        gm.check(config.params)
        gm.inverse(config.params)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"[tune]: {err}") from None
    try:
        check_tune_size(spec, config.params, config.scenario, config.settings)
    except limits.TooLarge as err:
        raise ConfigError(str(err)) from None
    return config, spec, rs


def load_tune_config(path) -> tuple[Config, TuneSpec, dict]:
    """``parse_tune_config`` of a TOML file (``ConfigError`` on anything wrong)."""
    return parse_tune_config(read_toml(path), pathlib.Path(path).resolve().parent)


def tuned_config(raw: dict, params: LoopParams, gains: dict[str, float],
                 base: pathlib.Path | None = None) -> dict:  # fmt: skip
    """The simulate configuration of ``raw`` (its ``[tune]`` dropped) with the observer of
    ``params`` written as ``theta l_o k_o`` (``K3`` dropped: it named the old $k_o$), the
    tuned controller ``gains`` written into ``[controller]``, and relative ``fit`` paths made
    absolute from ``base`` (the input configuration's folder: the tuned file lives elsewhere)."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items() if k != "tune"}
    for s in ("plant", "model"):
        fit = out.get(s, {}).get("fit")
        if base is not None and isinstance(fit, str) and not pathlib.Path(fit).is_absolute():
            out[s]["fit"] = str((pathlib.Path(base) / fit).resolve())
    obs = {k: v for k, v in out.get("observer", {}).items() if k != "K3"}
    obs.update({n: float(getattr(params.observer, n)) for n in OBSERVER_GAINS})
    ctl = dict(out.get("controller", {}))
    ctl.update({n: float(v) for n, v in gains.items() if n not in OBSERVER_GAINS})
    out["observer"], out["controller"] = obs, ctl
    return out
