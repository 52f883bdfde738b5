r"""The optimisers of a fit, run on every start side by side (one ``vmap``-ed, compiled call).

``warm_start_steps`` of Adam (optax) on the cost $\tfrac12 \|r(z)\|^2$, then Levenberg–Marquardt
on the residual vector $r(z)$ with the exact forward-mode Jacobian (``jax.jacfwd`` through the
``lax.scan``), Marquardt's diagonal scaling and accept/reject damping. Each start stops on its
own criterion (``STATUS``); the loop ends when every start has stopped or after
``max_iterations``. Both work on any residual function of a flat vector $z$: they know nothing
of models or records.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import lax

from piezojax.identify.model import FitOptions

#: Why a start's Levenberg–Marquardt iterations stopped, by status code (0: still running).
STATUS = {
    0: "did not converge",
    1: "converged: relative decrease of the cost below ftol",
    2: "converged: step below xtol",
    3: "converged: gradient below gtol",
    4: "stopped: no decrease of the cost possible (damping at its limit)",
}

Residual = Callable[[jax.Array], jax.Array]


def status_message(code: int) -> str:
    """What a Levenberg–Marquardt status code means (``STATUS``)."""
    return STATUS[code]


def _cost(residual: Residual):
    def cost(z):
        r = residual(z)
        return 0.5 * jnp.sum(r * r)

    return cost


def _jacobian_and_residual(residual: Residual):
    # Forward mode: p tangents through the scan are far cheaper on CPU than reverse mode's
    # stored trajectory for the p <= ~30 parameters of these models (jax-ml/jax#26145).
    return jax.jacfwd(lambda z: (residual(z), residual(z)), has_aux=True)


def start_costs(residual: Residual):
    """The compiled cost of every start, $(K, p) \\to (K,)$."""
    return jax.jit(jax.vmap(_cost(residual)))


def adam_warm_start(residual: Residual, Z: jax.Array, opts: FitOptions, bar):
    import optax  # here, not at the top: 0.1 s of the start of every command that does not fit

    """``opts.warm_start_steps`` Adam steps from every start (rows of ``Z``), in compiled chunks
    of ``opts.chunk`` steps (``bar`` updated between chunks); a step whose cost or gradient is
    not finite is skipped and the start goes back to its best point. Returns the best point of
    each start, its cost, and the number of steps taken."""
    costs_of = start_costs(residual)
    costs = costs_of(Z)
    if opts.warm_start_steps <= 0:
        return Z, costs, 0
    jac = _jacobian_and_residual(residual)
    opt = optax.adam(opts.learning_rate)

    def value_and_grad(z):
        J, r = jac(z)
        return 0.5 * jnp.sum(r * r), J.T @ r

    def one_start_chunk(z, state, best_z, best_c):
        def one(carry, _):
            z, state, best_z, best_c = carry
            c, g = value_and_grad(z)
            ok = jnp.isfinite(c) & jnp.all(jnp.isfinite(g))
            better = ok & (c < best_c)
            best_z = jnp.where(better, z, best_z)
            best_c = jnp.where(better, c, best_c)
            upd, new_state = opt.update(jnp.where(ok, g, 0.0), state, z)
            z = jnp.where(ok, optax.apply_updates(z, upd), best_z)
            return (z, new_state, best_z, best_c), None

        return lax.scan(one, (z, state, best_z, best_c), None, length=opts.chunk)[0]

    chunk = jax.jit(jax.vmap(one_start_chunk))
    state = jax.vmap(opt.init)(Z)
    best_z, best_c = Z, jnp.where(jnp.isfinite(costs), costs, jnp.inf)
    z = Z
    steps_done = 0
    while steps_done < opts.warm_start_steps:
        z, state, best_z, best_c = chunk(z, state, best_z, best_c)
        steps_done += opts.chunk
        bar.update(opts.chunk)
        bar.set_postfix_str(f"adam, best cost {float(jnp.min(best_c)):.3e}")
    final_c = costs_of(z)
    better = jnp.isfinite(final_c) & (final_c < best_c)
    Z = jnp.where(better[:, None], z, best_z)
    costs = jnp.where(better, final_c, best_c)
    return Z, costs, steps_done


def lm_step(residual: Residual, jac, opts: FitOptions, z, cost, lam, status, its):
    """One Levenberg–Marquardt iteration of one start: the damped Gauss–Newton step with
    Marquardt's diagonal scaling, accepted if it lowers the cost (damping / 3) else rejected
    (damping x 4); a start that has stopped (``status > 0``) stays where it is."""
    J, r = jac(z)
    g = J.T @ r
    H = J.T @ J
    d = jnp.maximum(jnp.diag(H), 1e-12 * jnp.max(jnp.diag(H)))
    step = -jnp.linalg.solve(H + lam * jnp.diag(d), g)
    z_new = z + step
    r_new = residual(z_new)
    c_new = 0.5 * jnp.sum(r_new * r_new)
    accept = jnp.isfinite(c_new) & (c_new < cost)
    rel = (cost - c_new) / jnp.maximum(cost, 1e-300)
    small_step = jnp.linalg.norm(step) <= opts.xtol * (jnp.linalg.norm(z) + opts.xtol)
    new_status = jnp.where(
        accept & (rel <= opts.ftol),
        1,
        jnp.where(
            small_step,
            2,
            jnp.where(jnp.max(jnp.abs(g)) <= opts.gtol, 3, jnp.where(lam > 1e12, 4, 0)),
        ),
    )
    running = status == 0
    z = jnp.where(running & accept, z_new, z)
    cost = jnp.where(running & accept, c_new, cost)
    lam = jnp.where(accept, jnp.maximum(lam / 3.0, 1e-12), lam * 4.0)
    status = jnp.where(running, new_status, status)
    return z, cost, lam, status, its + running


def levenberg_marquardt(residual: Residual, Z: jax.Array, costs: jax.Array, opts: FitOptions,
                        bar):  # fmt: skip
    """Up to ``opts.max_iterations`` Levenberg–Marquardt iterations of every start (rows of
    ``Z`` with their ``costs``), until every start has stopped. Returns the points, their
    costs, each start's status code (``STATUS``) and its iterations until it stopped."""
    jac = _jacobian_and_residual(residual)
    lm = jax.jit(jax.vmap(lambda *a: lm_step(residual, jac, opts, *a)))
    K = Z.shape[0]
    costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
    lam = jnp.full((K,), 1e-3)
    status = jnp.zeros((K,), dtype=int)
    its = jnp.zeros((K,), dtype=int)  # LM iterations of each start until it stopped
    # no start with a finite loss: LM could only raise its damping (nothing to iterate on)
    lm_iterations = opts.max_iterations if bool(jnp.any(jnp.isfinite(costs))) else 0
    for _ in range(lm_iterations):
        Z, costs, lam, status, its = lm(Z, costs, lam, status, its)
        bar.update(1)
        bar.set_postfix_str(f"LM, best cost {float(jnp.min(costs)):.3e}")
        if bool(jnp.all(status > 0)):
            break
    return Z, costs, status, its


__all__ = ["STATUS", "adam_warm_start", "levenberg_marquardt", "lm_step", "start_costs",
           "status_message"]  # fmt: skip
