r"""The least-squares problem of one fit: the records stacked, padded and masked, the free
parameters and the map from the optimiser's unconstrained vector $z$ to the masked output error.

The loss is the output error of the free-run simulation (no observer, no one-step-ahead
prediction), summed over one or several records of possibly different lengths (padded and
masked, simulated in one ``vmap``):

$$ \text{cost}(\theta) = \tfrac12 \sum_{r,k} m_{rk}\,\big(\hat y_{rk}(\theta) - y_{rk}\big)^2
   / (n\,s_y^2), $$

$m_{rk} \in \{0, 1\}$ excluding a warm-up segment and padding, $n = \sum m$, $s_y$ the standard
deviation of the measured output (so $\sqrt{2\,\text{cost}}$ is the NRMSE). A record whose
output's sum of squares overflows float64 is refused here (:class:`FitError`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from piezojax.identify.model import FitError, FitOptions, Model, ParamSpec
from piezojax.identify.records import Record
from piezojax.identify.simulate import simulate_record, stage_inputs
from piezojax.sim.integrate import tableau


def build_problem(
    model: Model,
    records: Sequence[Record],
    specs: Mapping[str, ParamSpec] | None,
    options: FitOptions,
) -> Problem:
    """The checked problem of fitting ``model`` to ``records``: ``specs`` override the model's
    defaults by name. Raises :class:`FitError` on an unknown parameter name, a spec that fails
    its check, no records, a record without output, and a problem with nothing to fit."""
    all_specs = model.default_specs()
    for name, s in (specs or {}).items():
        if name not in all_specs:
            raise FitError(f"unknown parameter '{name}' for model '{model.name}'; its parameters "
                           f"are {', '.join(model.param_names)}")  # fmt: skip
        all_specs[name] = s
    for s in all_specs.values():
        s.check()
    if not records:
        raise FitError("no records to fit")
    for r in records:
        if r.y is None:
            raise FitError(f"record '{r.name}' has no output to fit")
    prob = Problem(model, all_specs, list(records), options)
    if prob.p_count == 0:
        raise FitError("every parameter is fixed: nothing to fit")
    return prob


def _check_output(r: Record, unit: str) -> None:
    """Refuse a record whose output is not finite or whose sum of squares overflows float64."""
    # The loss, the rmse and the error bars are sums of squared outputs: where those overflow
    # float64 nothing can be fitted, so the record is refused here rather than fitted to a loss
    # of inf (or of 0, with a scale of inf).
    bad = np.nonzero(~np.isfinite(r.y))[0]
    if bad.size:
        raise FitError(f"record '{r.name}': output sample {int(bad[0])} is {r.y[bad[0]]}, not a "
                       "finite number")  # fmt: skip
    peak = float(np.max(np.abs(r.y))) if r.y.size else 0.0
    if not math.isfinite(peak * peak * r.y.size):
        raise FitError(f"record '{r.name}': the output reaches {peak:.3g} {unit}, so its sum of "
                       "squares (the loss, rmse and error bars) overflows float64; give the "
                       "output column in a larger unit (data.output_unit) or rescale "
                       "it")  # fmt: skip


class Problem:
    """Everything static about one fit (records stacked, padded and masked; the free parameters
    and their layout in the flat vector), and the residual."""

    def __init__(self, model, specs, records, opts: FitOptions):
        self.model, self.specs, self.opts = model, specs, opts
        self.tab = tableau(opts.method)
        self.R = len(records)
        self.names = [r.name for r in records]
        self.times = [r.t for r in records]
        self.data, self.mask = self._stack(records)
        self.n = int(self.mask.sum())
        for r in records:
            _check_output(r, model.output_unit)
        yv = np.concatenate([r.y[(r.t - r.t[0]) >= opts.warmup] for r in records])
        self.y_scale = float(np.std(yv)) or 1.0
        self.free = [n for n in model.param_names if not specs[n].fixed]
        self.sizes = [self.R if n in model.initial_names else 1 for n in self.free]
        self.p_count = int(sum(self.sizes))
        if self.n <= self.p_count:
            raise FitError(f"too few samples in the loss ({self.n}) for {self.p_count} free "
                           "parameters: lengthen the records or shorten the warm-up")  # fmt: skip

    def _stack(self, records) -> tuple[dict, np.ndarray]:
        """The records' stage inputs, outputs, loss masks (warm-up and padding excluded) and
        steps, padded to the longest record (JAX arrays), and the masks (NumPy, (R, N_max))."""
        opts = self.opts
        sampling = opts.sampling or self.model.input_sampling
        n_max = max(r.t.size for r in records)
        su, sdu, ys, masks, dts = [], [], [], [], []
        for r in records:
            a, b = stage_inputs(r.u, r.dt, sampling, self.tab, opts.substeps)
            pad = n_max - r.t.size
            su.append(np.pad(a, ((0, pad), (0, 0), (0, 0)), mode="edge"))
            sdu.append(np.pad(b, ((0, pad), (0, 0), (0, 0)), mode="edge"))
            ys.append(np.pad(r.y, (0, pad)))
            m = (r.t - r.t[0]) >= opts.warmup
            masks.append(np.pad(m.astype(float), (0, pad)))
            dts.append(r.dt)
        mask = np.stack(masks)
        data = dict(
            su=jnp.asarray(np.stack(su)), sdu=jnp.asarray(np.stack(sdu)),
            y=jnp.asarray(np.stack(ys)), mask=jnp.asarray(mask), dt=jnp.asarray(dts),
        )  # fmt: skip
        return data, mask

    # -- parameter vectors ------------------------------------------------------------------
    def split(self, v):
        """The flat free vector ``v`` as a dict of its parts by name (R values for initial
        states)."""
        out, i = {}, 0
        for n, s in zip(self.free, self.sizes, strict=True):
            out[n] = v[i : i + s]
            i += s
        return out

    def params_from_physical(self, x):
        """All parameters as a dict of arrays of shape (R,) from the flat free vector ``x``."""
        free = self.split(x)
        p = {}
        for n in self.model.param_names:
            if n in free:
                p[n] = jnp.broadcast_to(free[n], (self.R,))
            else:
                p[n] = jnp.full((self.R,), self.specs[n].value)
        return p

    def physical(self, z):
        parts = self.split(z)
        return jnp.concatenate([self.specs[n].from_unconstrained(parts[n]) for n in self.free])

    def unconstrained(self, x: np.ndarray) -> np.ndarray:
        parts = self.split(np.asarray(x, dtype=float))
        return np.concatenate([self.specs[n].to_unconstrained(parts[n]) for n in self.free])

    def initial_physical(self) -> np.ndarray:
        return np.concatenate(
            [np.full(s, self.specs[n].value) for n, s in zip(self.free, self.sizes, strict=True)]
        )

    def free_labels(self) -> list[str]:
        """The names of the flat free vector's entries (initial states of several records
        suffixed ``[r]``)."""
        names = []
        for n, s in zip(self.free, self.sizes, strict=True):
            names += [n] if s == 1 else [f"{n}[{r}]" for r in range(s)]
        return names

    def starting_points(self, starts: np.ndarray | None = None) -> np.ndarray:
        """The starts in unconstrained coordinates, shape (K, p): ``starts`` (physical units,
        (K, p)) if given, else the specs' values then ``opts.starts - 1`` random perturbations
        (standard deviation ``opts.spread``) of their unconstrained coordinates."""
        opts = self.opts
        if starts is not None:
            x_starts = np.atleast_2d(np.asarray(starts, dtype=float))
            if x_starts.shape[1] != self.p_count:
                raise FitError(f"starts must have {self.p_count} columns, got "
                               f"{x_starts.shape[1]}")  # fmt: skip
            z_starts = np.stack([self.unconstrained(x) for x in x_starts])
            if not np.all(np.isfinite(z_starts)):
                raise FitError("a start lies outside the parameter bounds")
            return z_starts
        z0 = self.unconstrained(self.initial_physical())
        rng = np.random.default_rng(opts.seed)
        K = max(1, opts.starts)
        return z0 + opts.spread * rng.standard_normal((K, z0.size)) * (np.arange(K) > 0)[:, None]

    # -- simulation and residuals -----------------------------------------------------------
    def simulate(self, x):
        """Outputs (R, N_max) for the flat physical free vector ``x``."""
        p = self.params_from_physical(x)
        d = self.data
        sim = jax.vmap(
            lambda p, a, b, dt: simulate_record(
                self.model, p, a, b, dt, self.tab, self.opts.substeps
            )
        )
        return sim(p, d["su"], d["sdu"], d["dt"])

    def error(self, x):
        """Masked output error (R·N_max,) in output units."""
        d = self.data
        e = self.simulate(x) - d["y"]
        return jnp.where(d["mask"] > 0, e, 0.0).ravel()

    def residual(self, z):
        """Scaled residual: $\\sqrt{2\\,\\text{cost}}$ is its norm."""
        return self.error(self.physical(z)) / (self.y_scale * math.sqrt(self.n))


__all__ = ["Problem", "build_problem"]
