r"""References and disturbances: pure functions of time with pytree parameters (SPEC §4).

Every signal has ``value(t)`` and ``rate(t)`` (its time derivative, the feed-forward $f^{d\prime}$
for a reference). All parameters are array leaves, so a batch of signals of the same kind can be
``vmap``-ed over and differentiated through. Units follow the quantity: mN for references and
disturbances (a disturbance is in mN/s: it enters $f'$ directly), s for times, rad/s for
frequencies.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

from piezojax._pytree import pytree_dataclass


def _f(x, dtype=None):
    return jnp.asarray(x, dtype=dtype)


@pytree_dataclass
class Squdel:
    r"""The letter's smooth square wave: $f^d(t) = a\cos(\omega t)/\sqrt{\kappa^2 \sin^2(\omega t)
    + \cos^2(\omega t)} + b$, with $f^{d\prime} = -a\kappa^2\omega\sin(\omega t)/(\cos^2(\omega t)
    + \kappa^2 \sin^2(\omega t))^{3/2}$. Paper: $\omega = 1$ rad/s, $\kappa = 0.09$, $a = b = 1$."""

    omega: Array
    kappa: Array
    amplitude: Array
    offset: Array

    @classmethod
    def create(cls, omega=1.0, kappa=0.09, amplitude=1.0, offset=1.0, dtype=None):
        return cls(_f(omega, dtype), _f(kappa, dtype), _f(amplitude, dtype), _f(offset, dtype))

    def value(self, t: ArrayLike) -> Array:
        s, c = jnp.sin(self.omega * t), jnp.cos(self.omega * t)
        return self.amplitude * c / jnp.sqrt(self.kappa**2 * s * s + c * c) + self.offset

    def rate(self, t: ArrayLike) -> Array:
        s, c = jnp.sin(self.omega * t), jnp.cos(self.omega * t)
        d = c * c + self.kappa**2 * s * s
        return -self.amplitude * self.kappa**2 * self.omega * s / (d * jnp.sqrt(d))


@pytree_dataclass
class Constant:
    """A constant signal."""

    level: Array

    @classmethod
    def create(cls, level=0.0, dtype=None):
        return cls(_f(level, dtype))

    def value(self, t: ArrayLike) -> Array:
        return self.level + jnp.zeros_like(jnp.asarray(t, dtype=self.level.dtype))

    def rate(self, t: ArrayLike) -> Array:
        return jnp.zeros_like(self.value(t))


@pytree_dataclass
class Step:
    """``initial`` before ``time``, ``final`` from ``time`` on. Its rate is taken as 0 (the impulse
    at the jump is not fed forward)."""

    time: Array
    initial: Array
    final: Array

    @classmethod
    def create(cls, time=1.0, initial=0.0, final=1.0, dtype=None):
        return cls(_f(time, dtype), _f(initial, dtype), _f(final, dtype))

    def value(self, t: ArrayLike) -> Array:
        return jnp.where(t >= self.time, self.final, self.initial)

    def rate(self, t: ArrayLike) -> Array:
        return jnp.zeros_like(self.value(t))


@pytree_dataclass
class SumOfSines:
    r"""$b + \sum_i a_i \sin(\omega_i t + \phi_i)$, with arrays ``amplitudes``, ``omegas``
    [rad/s], ``phases`` [rad] of equal length."""

    offset: Array
    amplitudes: Array
    omegas: Array
    phases: Array

    @classmethod
    def create(cls, amplitudes, omegas, phases=None, offset=0.0, dtype=None):
        amplitudes = jnp.atleast_1d(_f(amplitudes, dtype))
        omegas = jnp.atleast_1d(_f(omegas, dtype))
        phases = jnp.zeros_like(amplitudes) if phases is None else jnp.atleast_1d(_f(phases, dtype))
        if not (amplitudes.shape == omegas.shape == phases.shape):
            raise ValueError("SumOfSines: amplitudes, omegas and phases must have equal length")
        return cls(_f(offset, dtype), amplitudes, omegas, phases)

    def value(self, t: ArrayLike) -> Array:
        t = jnp.asarray(t)[..., None]
        return self.offset + jnp.sum(self.amplitudes * jnp.sin(self.omegas * t + self.phases), -1)

    def rate(self, t: ArrayLike) -> Array:
        t = jnp.asarray(t)[..., None]
        w = self.amplitudes * self.omegas
        return jnp.sum(w * jnp.cos(self.omegas * t + self.phases), -1)


def unit_pulse(x: ArrayLike) -> Array:
    r"""The unit rectangle $\Pi(x) = 1$ on $[-1/2, 1/2)$, else 0."""
    return jnp.where((x >= -0.5) & (x < 0.5), 1.0, 0.0)


@pytree_dataclass
class PaperDisturbance:
    r"""The letter's disturbance $\delta(t) = G\,[2\cos t + 1 + 2\Pi(t - 6) - 2\Pi(t - 7)]$ (SPEC §4):
    $+2G$ on $[5.5, 6.5)$ and $-2G$ on $[6.5, 7.5)$ on top of $G(2\cos t + 1)$. $G$ = ``gain``."""

    gain: Array

    @classmethod
    def create(cls, gain=1.0, dtype=None):
        return cls(_f(gain, dtype))

    def value(self, t: ArrayLike) -> Array:
        t = jnp.asarray(t)
        pulses = 2.0 * unit_pulse(t - 6.0) - 2.0 * unit_pulse(t - 7.0)
        return self.gain * (2.0 * jnp.cos(t) + 1.0 + pulses.astype(t.dtype))

    def rate(self, t: ArrayLike) -> Array:
        return -2.0 * self.gain * jnp.sin(jnp.asarray(t))


@pytree_dataclass
class SignalSum:
    """The sum of several signals (a tuple of any of the above)."""

    terms: tuple

    def value(self, t: ArrayLike) -> Array:
        return sum(s.value(t) for s in self.terms)

    def rate(self, t: ArrayLike) -> Array:
        return sum(s.rate(t) for s in self.terms)


SIGNAL_KINDS = {
    "squdel": Squdel,
    "constant": Constant,
    "step": Step,
    "sines": SumOfSines,
    "paper": PaperDisturbance,
}


def measurement_noise(noise_key: Array, std: ArrayLike, n: ArrayLike, dtype=None) -> Array:
    """The noise [mN] of sample ``n`` (held over step n): ``std * N(0, 1)`` from
    ``fold_in(noise_key, n)``, independent of how the horizon is split into blocks or chunks."""
    return std * jax.random.normal(jax.random.fold_in(noise_key, n), (), dtype)
