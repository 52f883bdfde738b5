r"""The tuned gains and their feasible reparametrisation (``GainMap``).

What is tuned: any subset of the controller gains ``l k1 k2 L1 M1 L2 M2`` (barrier law),
``k_p k_i`` (PI+FF), ``beta alpha`` (SMC+FF) and the observer's ``theta l_o k_o``, each inside a
box $[x_\mathrm{lo}, x_\mathrm{hi}]$ from the configuration.

**Feasibility by construction** (``GainMap``). The optimiser moves an unconstrained vector
$z \in \mathbb{R}^d$; gain $i$ is

$$ x_i = \exp\big(\log a_i + (\log b_i - \log a_i)\,\mathrm{sigmoid}(z_i)\big) \in [a_i, b_i], $$

log-uniform in its *effective* box $[a_i, b_i]$: the configured box intersected with the
feasible region given the gains computed before it (in the order ``theta l_o k_o l k1 k2 L1 M1
L2 M2 k_p k_i beta alpha``):

- observer: $S \succ 0 \iff k_o l_o < \theta^3$ (SPEC §2), kept with a margin
  $k_o l_o \le \rho\,\theta^3$, $\rho = 1 -$ ``margin``: $b_{k_o} = \min(b, \rho\theta^3/l_o)$;
  with $k_o$ fixed, $b_{l_o} = \min(b, \rho\theta^3/k_o)$; with both fixed,
  $a_\theta = \max(a, (k_o l_o/\rho)^{1/3})$. $S \succ 0$ implies $\Lambda - KC$ Hurwitz;
- saturations: $a_{M} = \max(a, (1 + \text{margin}) L)$ (or $b_L = \min(b, M/(1+\text{margin}))$
  with $M$ fixed), so $M > L > 0$;
- barrier: $a_l = \max(a, (1 + \text{margin})\,\sup|e(0)|)$ over the scenario distribution
  (Assumption 4 for every scenario it can draw);
- every gain positive ($a_i > 0$).

Since every $x_i$ lies in a closed interval inside the open feasible set, no value of $z$ —
so no optimiser step, whatever its size — leaves the region (tested). ``GainMap.check`` verifies
at set-up that every effective box is non-empty at every corner of the box (else a
``ConfigError`` says which bound to move). Random search draws $\mathrm{sigmoid}(z_i) \sim
U(0, 1)$: the same box, the same map.

Units: gains as in ``controllers`` and ``observer``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from piezojax._pytree import replace
from piezojax.sim.loop import LoopParams

#: Every tunable gain, in the order the map computes them (later bounds depend on earlier gains).
ORDER = ("theta", "l_o", "k_o", "l", "k1", "k2", "L1", "M1", "L2", "M2", "k_p", "k_i", "beta",
         "alpha")  # fmt: skip
OBSERVER_GAINS = ("theta", "l_o", "k_o")
#: The controller gains each law reads (what makes sense to tune for it).
LAW_GAINS = {
    "blf": ("l", "k1", "k2", "L1", "M1", "L2", "M2"),
    "blf_full_state": ("l", "k1", "k2", "L1", "M1", "L2", "M2"),
    "pi_ff": ("k_p", "k_i"),
    "smc_ff": ("beta", "alpha"),
}


def gain_of(params: LoopParams, name: str) -> Array:
    """The value of gain ``name`` in ``params`` (the observer's or the controller's)."""
    src = params.observer if name in OBSERVER_GAINS else params.controller
    return getattr(src, name)


@dataclasses.dataclass(frozen=True)
class GainMap:
    """$z \\mapsto$ gains, feasible by construction (module docstring). Static and hashable.

    ``names``: the tuned gains (in ``ORDER``); ``box``: their ``(low, high)``; ``e0_max``
    [mN]: $\\sup|e(0)|$ over the scenarios (bounds ``l`` from below); ``margin``: relative
    distance kept from the boundaries ($k_o l_o \\le (1 - m)\\theta^3$, $M \\ge (1 + m) L$,
    $l \\ge (1 + m) e_0$)."""

    names: tuple[str, ...]
    box: tuple[tuple[float, float], ...]
    e0_max: float = 0.0
    margin: float = 1e-3

    def __post_init__(self):
        names = tuple(n for n in ORDER if n in self.names)
        unknown = set(self.names) - set(ORDER)
        if unknown:
            raise ValueError(
                f"unknown tunable gains {sorted(unknown)}; tunable: {', '.join(ORDER)}"
            )
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"tuned gains listed twice: {self.names}")
        if len(self.box) != len(self.names):
            raise ValueError("one (low, high) box per tuned gain")
        box = dict(zip(self.names, self.box, strict=True))
        for n, (lo, hi) in box.items():
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
                raise ValueError(f"box of {n} must be 0 < low < high (finite), got [{lo}, {hi}]")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "box", tuple((float(box[n][0]), float(box[n][1])) for n in names))

    @property
    def dim(self) -> int:
        return len(self.names)

    def bounds(self, params: LoopParams, z: Array) -> tuple[LoopParams, dict]:
        """The gains of ``z`` written into ``params`` and each gain's effective ``(a, b)``."""
        rho = 1.0 - self.margin
        val = {n: gain_of(params, n) for n in ORDER}
        eff = {}
        tuned = set(self.names)
        for i, n in enumerate(self.names):
            lo, hi = (jnp.asarray(x, z.dtype) for x in self.box[i])
            if n == "theta" and not {"l_o", "k_o"} & tuned:
                lo = jnp.maximum(lo, jnp.cbrt(val["k_o"] * val["l_o"] / rho))
            if n == "l_o" and "k_o" not in tuned:
                hi = jnp.minimum(hi, rho * val["theta"] ** 3 / val["k_o"])
            if n == "k_o":
                hi = jnp.minimum(hi, rho * val["theta"] ** 3 / val["l_o"])
            if n == "l":
                lo = jnp.maximum(lo, (1.0 + self.margin) * self.e0_max)
            for L, M in (("L1", "M1"), ("L2", "M2")):
                if n == M:
                    lo = jnp.maximum(lo, (1.0 + self.margin) * val[L])
                if n == L and M not in tuned:
                    hi = jnp.minimum(hi, val[M] / (1.0 + self.margin))
            eff[n] = (lo, hi)
            s = jax.nn.sigmoid(z[i])
            x = jnp.exp(jnp.log(lo) + (jnp.log(hi) - jnp.log(lo)) * s)
            val[n] = jnp.clip(x, lo, hi)  # exp(log) may round a hair outside [lo, hi]
        return self._write(params, val), eff

    def __call__(self, params: LoopParams, z: Array) -> LoopParams:
        """``params`` with the tuned gains set from ``z`` (shape ``(dim,)``)."""
        return self.bounds(params, z)[0]

    def _write(self, params: LoopParams, val: dict) -> LoopParams:
        obs = {n: val[n] for n in OBSERVER_GAINS if n in self.names}
        ctl = {n: val[n] for n in self.names if n not in OBSERVER_GAINS}
        return replace(params, observer=replace(params.observer, **obs),
                       controller=replace(params.controller, **ctl))  # fmt: skip

    def inverse(self, params: LoopParams) -> np.ndarray:
        """The ``z`` of the gains in ``params`` (``ValueError`` if one is outside its effective
        box): where tuning starts."""
        z = np.zeros(self.dim)
        p = params
        for i, n in enumerate(self.names):
            _, eff = self.bounds(p, jnp.asarray(z))
            lo, hi = (float(x) for x in eff[n])
            x = float(gain_of(params, n))
            if not lo < x < hi:
                raise ValueError(
                    f"initial {n} = {x:.6g} is outside its feasible box ({lo:.6g}, {hi:.6g}); "
                    f"widen tune.box.{n} or change the initial gain"
                )
            s = (math.log(x) - math.log(lo)) / (math.log(hi) - math.log(lo))
            z[i] = math.log(s / (1.0 - s))
        return z

    def check(self, params: LoopParams) -> None:
        """Raise ``ValueError`` if some effective box is empty at some corner of the box."""
        d = self.dim
        if d == 0:
            raise ValueError("no gains to tune: list some in tune.gains")
        corners = np.array(np.meshgrid(*[[-np.inf, np.inf]] * d, indexing="ij")).reshape(d, -1).T
        if len(corners) > 4096:  # 13+ gains: random corners
            rng = np.random.default_rng(0)
            corners = np.where(rng.random((4096, d)) < 0.5, -np.inf, np.inf)
        eff = jax.vmap(lambda z: self.bounds(params, z)[1])(jnp.asarray(corners))
        for n in self.names:
            lo, hi = (np.asarray(x) for x in eff[n])
            bad = ~(lo < hi)
            if bad.any():
                raise ValueError(
                    f"the feasible box of {n} is empty for some gains in the box (e.g. "
                    f"[{lo[bad][0]:.6g}, {hi[bad][0]:.6g}]); narrow the boxes of the gains it "
                    "depends on (k_o l_o < theta^3, M > L, l > max|e(0)|) or widen its own"
                )


def gain_values(gm: GainMap, params: LoopParams) -> dict[str, float]:
    """The tuned gains of ``gm`` in ``params``, as floats by name."""
    return {n: float(gain_of(params, n)) for n in gm.names}
