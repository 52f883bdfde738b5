r"""The nonlinear observer of Theorem 1 (SPEC §2): its gain, feasibility and error dynamics.

Extended state $x = (f, h, \delta)$, output $y = f$,
$\Lambda = [[0, l_o, 0], [0, 0, 1], [k_o, 0, 0]]$, $C = [1, 0, 0]$. $S$ solves
$\theta S + \Lambda^\top S + S \Lambda - C^\top C = 0$ and $K = S^{-1} C^\top$, which in closed
form is $K = (3\theta,\ 3\theta^2/l_o,\ (\theta^3 + 2 k_o l_o)/l_o)$.
Units: $\theta$ 1/s; $K_1$ 1/s, $K_2$ 1/(mN·s) (h is in µm-equivalents of force/k_ob), $K_3$ 1/s².
"""

from __future__ import annotations

import warnings

import jax.numpy as jnp
import numpy as np
from jax import Array

from piezojax._pytree import pytree_dataclass


@pytree_dataclass
class ObserverGains:
    """Design parameters of the observer: ``theta`` (> 0), ``l_o`` (> 0), ``k_o`` (> 0)."""

    theta: Array
    l_o: Array
    k_o: Array

    @classmethod
    def create(cls, theta=8.8, l_o=10.2, k_o=None, dtype=None) -> ObserverGains:
        """Nominal gains by default; ``k_o=None`` picks the value that makes $K_3 = 200$."""
        if k_o is None:
            k_o = k_o_for_K3(theta, l_o, 200.0)
        return cls(*(jnp.asarray(x, dtype=dtype) for x in (theta, l_o, k_o)))


def k_o_for_K3(theta: float, l_o: float, K3: float) -> float:
    r"""$k_o = K_3/2 - \theta^3/(2 l_o)$, the value for which the closed form gives $K_3$."""
    return K3 / 2.0 - theta**3 / (2.0 * l_o)


def lambda_matrix(l_o, k_o) -> Array:
    """$\\Lambda$ of SPEC §2."""
    z = jnp.zeros_like(jnp.asarray(l_o))
    o = jnp.ones_like(z)
    return jnp.stack([jnp.stack([z, l_o, z]), jnp.stack([z, z, o]), jnp.stack([k_o, z, z])])


def solve_S(g: ObserverGains) -> Array:
    r"""$S$ from $\theta S + \Lambda^\top S + S \Lambda = C^\top C$, solved numerically.

    The Lyapunov-like equation is linear in $S$: with row-major vectorisation,
    $(\theta I_9 + \Lambda^\top \otimes I_3 + I_3 \otimes \Lambda^\top)\,\mathrm{vec}(S)
    = \mathrm{vec}(C^\top C)$, a 9×9 solve that JAX differentiates. At the nominal gains $S$ is
    badly conditioned (condition number ≈ 6.5e4), so use float64 when its value matters. Exactly
    on the boundary $k_o l_o = \theta^3$ the 9×9 system is singular and the result is not finite.
    """
    Lam = lambda_matrix(g.l_o, g.k_o)
    eye3 = jnp.eye(3, dtype=Lam.dtype)
    M = g.theta * jnp.eye(9, dtype=Lam.dtype) + jnp.kron(Lam.T, eye3) + jnp.kron(eye3, Lam.T)
    rhs = jnp.zeros((3, 3), Lam.dtype).at[0, 0].set(1.0).reshape(9)
    S = jnp.linalg.solve(M, rhs).reshape(3, 3)
    return 0.5 * (S + S.T)


def observer_gain(g: ObserverGains, method: str = "closed_form") -> Array:
    r"""$K = S^{-1} C^\top$ (shape (3,)).

    ``method="closed_form"`` (used by the closed loop: exact and cheap) returns
    $(3\theta, 3\theta^2/l_o, (\theta^3 + 2 k_o l_o)/l_o)$; ``method="lyapunov"`` solves for $S$
    and then $S K = C^\top$. The two agree to the conditioning of $S$ (tested).
    """
    if method == "closed_form":
        th, lo, ko = g.theta, g.l_o, g.k_o
        return jnp.stack([3.0 * th, 3.0 * th**2 / lo, (th**3 + 2.0 * ko * lo) / lo])
    if method == "lyapunov":
        S = solve_S(g)
        e1 = jnp.zeros(3, S.dtype).at[0].set(1.0)
        return jnp.linalg.solve(S, e1)
    raise ValueError(f"observer_gain method must be 'closed_form' or 'lyapunov', got {method!r}")


def error_eigenvalues(g: ObserverGains) -> np.ndarray:
    r"""Eigenvalues of $\Lambda - K C$ (closed form K): $-\theta - r$ and
    $-\theta + r/2 \pm i\,(\sqrt3/2)\,r$ with $r = \sqrt[3]{k_o l_o}$; the characteristic
    polynomial is $(\lambda + \theta)^3 + k_o l_o$."""
    th, lo, ko = (float(x) for x in (g.theta, g.l_o, g.k_o))
    K = np.array([3 * th, 3 * th**2 / lo, (th**3 + 2 * ko * lo) / lo])
    Lam = np.array([[0, lo, 0], [0, 0, 1], [ko, 0, 0]], dtype=float)
    return np.linalg.eigvals(Lam - np.outer(K, [1.0, 0.0, 0.0]))


class InfeasibleObserverError(ValueError):
    """Observer gains for which the error dynamics $\\Lambda - KC$ are not Hurwitz."""


def check_observer(g: ObserverGains, name: str = "observer") -> None:
    r"""Raise when the observer would diverge; warn when only Theorem 1's proof is voided.

    Error: a gain $\le 0$ or not finite, or $\Lambda - KC$ not Hurwitz, i.e.
    $\theta \le \tfrac12 \sqrt[3]{k_o l_o}$ (SPEC §5). Warning: $S \not\succ 0$, i.e.
    $l_o \ge \theta^3/k_o$ (SPEC §2): the simulation is still stable but Theorem 1 no longer applies.
    """
    th, lo, ko = (float(x) for x in (g.theta, g.l_o, g.k_o))
    for n, x in (("theta", th), ("l_o", lo), ("k_o", ko)):
        if not np.isfinite(x) or x <= 0:
            raise InfeasibleObserverError(f"{name}.{n} must be a finite number > 0, got {x}")
    r = np.cbrt(ko * lo)
    if th <= 0.5 * r:
        raise InfeasibleObserverError(
            f"{name}: error dynamics Lambda - K C are not Hurwitz (theta = {th} <= "
            f"cbrt(k_o l_o)/2 = {0.5 * r:.6g}); raise theta or lower k_o, l_o"
        )
    if lo >= th**3 / ko:
        warnings.warn(
            f"{name}: S is not positive definite (l_o = {lo} >= theta^3/k_o = {th**3 / ko:.6g}); "
            "the observer is stable but Theorem 1 no longer applies",
            stacklevel=2,
        )
