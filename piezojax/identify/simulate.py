r"""Free-run simulation of a :class:`~piezojax.identify.model.Model` over a record: the input
at the solver's stage times (:func:`stage_inputs`), one record's output (:func:`simulate_record`)
and the prediction on a record's input (:func:`predict`). The integrator is the closed loop's
fixed-step Runge–Kutta (``piezojax.sim.integrate``); the model's vector field is all it knows of
the physics.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from piezojax.identify.model import INPUT_SAMPLINGS, FitError, Model
from piezojax.identify.records import Record
from piezojax.sim.integrate import Tableau, rk_step, tableau


def _sample_nodes(tab: Tableau, substeps: int) -> np.ndarray:
    """Fractions $(s + c_i)/S$ of a sample interval at which the input is needed, (S, stages)."""
    return (np.arange(substeps)[:, None] + np.asarray(tab.c)[None, :]) / substeps


def stage_inputs(
    u: np.ndarray, dt: float, sampling: str, tab: Tableau, substeps: int
) -> tuple[np.ndarray, np.ndarray]:
    r"""The input and its derivative at every stage time of every sub-step, each of shape
    ``(N - 1, substeps, stages)``, from ``N`` samples of $u$ with step $\Delta t$.

    ``zoh``: $u$ held, $u' = 0$. ``linear``: $u$ linear between samples, $u'$ the slope.
    ``fourier``: the periodic band-limited interpolation (FFT zero padding; the record must be
    a whole number of periods, as the benchmark's multisine is), its exact derivative; needs a
    tableau with nodes in $\{0, 1/2, 1\}$ (``rk4``, ``euler``).
    """
    u = np.asarray(u, dtype=float)
    tau = _sample_nodes(tab, substeps)  # (S, stages)
    if sampling == "zoh":
        us = np.broadcast_to(u[:-1, None, None], (u.size - 1, *tau.shape))
        return np.array(us), np.zeros_like(us)
    if sampling == "linear":
        slope = np.diff(u) / dt
        return u[:-1, None, None] + slope[:, None, None] * dt * tau, np.broadcast_to(
            slope[:, None, None], (u.size - 1, *tau.shape)
        ).copy()
    if sampling == "fourier":
        L = 2 * substeps
        idx = tau * L
        if not np.allclose(idx, np.round(idx)):
            raise FitError(f"fourier input sampling needs an integrator with stage nodes in "
                           f"{{0, 1/2, 1}} (rk4, euler), not {tab.name}")  # fmt: skip
        n = u.size
        spec = np.fft.rfft(u)
        if n % 2 == 0:
            spec[-1] = 0.0  # the Nyquist bin has no defined phase: drop it
        omega = 2 * np.pi * np.fft.rfftfreq(n, dt)
        fine = np.fft.irfft(spec, n * L) * L
        dfine = np.fft.irfft(spec * 1j * omega, n * L) * L
        k = np.arange(n - 1)[:, None, None] * L + np.round(idx).astype(int)[None]
        return fine[k], dfine[k]
    raise FitError(f"input sampling must be one of {INPUT_SAMPLINGS}, got {sampling!r}")


def simulate_record(
    model: Model,
    p: Mapping[str, Any],
    stage_u: jax.Array,
    stage_du: jax.Array,
    dt: Any,
    tab: Tableau,
    substeps: int,
) -> jax.Array:
    """Free-run the model over one record: the output at every sample, shape ``(N,)``.

    ``stage_u``, ``stage_du`` as from :func:`stage_inputs`; $x(t_0)$ = ``initial_state(p)``;
    each sample interval is ``substeps`` explicit RK steps of ``dt / substeps``.
    """
    h = dt / substeps
    x0 = tuple(jnp.asarray(x) for x in model.initial_state(p))

    def field(x, w):
        return tuple(model.vector_field(p, x, w)), None

    def sub(x, w):
        return rk_step(field, x, h, w, tab)[0], None

    def sample(x, w):
        x, _ = lax.scan(sub, x, w)
        return x, model.output(p, x)

    _, ys = lax.scan(sample, x0, (stage_u, stage_du))
    return jnp.concatenate([jnp.asarray(model.output(p, x0))[None], ys])


def predict(
    model: Model,
    params: Mapping[str, Any],
    record: Record,
    *,
    method: str = "rk4",
    substeps: int = 1,
    sampling: str | None = None,
) -> np.ndarray:
    """The model's free-run output on ``record``'s input with scalar ``params`` (all names)."""
    tab = tableau(method)
    su, sdu = stage_inputs(record.u, record.dt, sampling or model.input_sampling, tab, substeps)
    p = {n: jnp.asarray(float(np.ravel(params[n])[0])) for n in model.param_names}
    sim = jax.jit(lambda p, a, b: simulate_record(model, p, a, b, record.dt, tab, substeps))
    return np.asarray(sim(p, jnp.asarray(su), jnp.asarray(sdu)))


__all__ = ["predict", "simulate_record", "stage_inputs"]
