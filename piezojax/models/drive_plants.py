r"""Closed-loop plants whose actuator is one of the richer fitted models: plants with internal
states, carried by the closed loop (``piezojax.sim.loop``) after its seven.

Every free-motion actuator model of ``piezojax.identify.hysteresis`` is
$\tau \rho' + \alpha_1 \rho = Y$ for some drive $Y$ [µm] (a function of internal states and u).
In contact with the object (SPEC §1: $\tau \rho' + \alpha_1 \rho = Y - pF$,
$c_{ob}\rho' + k_{ob}\rho = F$) the force obeys $f' = -a_1 f + a_4 Y' + a_5 Y + \delta$,
$a_4 = c_{ob}/e_2$, $a_5 = k_{ob}/e_2$, $e_2 = \tau + p c_{ob}$ (``params.contact_coefficients``).
Writing $Y = d_p u - h$ for a reference gain $d_p$ makes this the loop's
force equation exactly ($f' = -a_1 f + a_2 v + a_3 u - a_4 h' - a_5 h + \delta$, $a_2 = d_p a_4$,
$a_3 = d_p a_5$) with $h' = d_p v - Y'$: the loop keeps its state $(f, h, u, \ldots)$,
integrates the internal states $x$ in the same Runge–Kutta steps, and asks the plant for
$(h', x')$ (``rates``). $h(0)$ is the scenario's ``h0`` (an offset of $h$ against $d_p u - Y$);
$x(0)$ = ``x0`` (default 0: a virgin actuator at u = 0).

- ``PIPlantParams``: Prandtl–Ishlinskii, $Y = w_0 u + \sum_i w_i z_i$, plays $z_i$ of threshold
  $r_i$ [V] smoothed by $\epsilon$ [V] (``hysteresis.play_rate``):
  $z_i' = \max(u', 0)\,S((u - z_i - r_i)/\epsilon) + \min(u', 0)\,S((z_i - u - r_i)/\epsilon)$;
  $d_p = w_0 + \sum_i w_i$ (the static gain).
- ``CreepPlantParams``: Bouc-Wen in the loop form (``hysteresis.loop_form_rate``, the law of
  ``piezojax.identify.models.DISPLACEMENT``: $q' = a|u'|u - B|u'|q + g u' |u - (B/a) q|$) with
  a creep element in series, $c' = (k_c u - c)/\tau_c$: $Y = k u + q + c$, $d_p = k + a/B$
  (the classical $d_p = k + A$, so that at $k_c = 0$ the loop's $h$ is the classical $A u - q$
  and the plant is the classical one in both loop modes, tested; needs $B \ne 0$).
- ``TwoPolePlantParams``: the same Bouc-Wen drive behind two real poles, $\alpha_2 \rho_1' +
  \rho_1 = k u + q$ then $\tau_2 \rho' + \alpha_1 \rho = \rho_1 - pF$: $Y = \rho_1$, $\tau = \tau_2$,
  $d_p = k + a/B$ (the object's force acts on the output pole).

Observer and controller keep their classical Bouc-Wen model (``LoopParams.model``): these plants
are for the model-mismatch study of what the letter's controller does on the fitted actuator.
Units: µm, V, s, mN (SPEC).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from piezojax._pytree import pytree_dataclass, static_field
from piezojax.models.hysteresis import loop_form_rate, play_rate
from piezojax.models.params import contact_coefficients


@pytree_dataclass
class PIPlantCoefficients:
    """What the loop's step reads of a Prandtl–Ishlinskii plant: $a_1 \\ldots a_5$ (as
    ``params.ForceCoefficients``, with $d_p = w_0 + \\sum w_i$), the weights ``w0`` [µm/V] and
    ``weights`` (m,) [µm/V], ``thresholds`` (m,) [V], ``eps`` [V] and the plays' initial ``z0``."""

    a1: Array
    a2: Array
    a3: Array
    a4: Array
    a5: Array
    d_p: Array
    w0: Array
    weights: Array
    thresholds: Array
    eps: Array
    z0: Array

    @property
    def n_internal(self) -> int:
        """Internal states the loop carries after its seven (static: the weights' length)."""
        return int(self.weights.shape[-1])

    def internal_state(self) -> Array:
        return self.z0

    def rates(self, z: Array, u: Array, v: Array) -> tuple[Array, Array]:
        """$(h', z')$ at plays $z$, voltage $u$ [V] and rate $v$ [V/s]."""
        dz = play_rate(z, u, v, self.thresholds, self.eps)
        dY = self.w0 * v + jnp.sum(self.weights * dz, axis=-1)
        return self.d_p * v - dY, dz


@pytree_dataclass
class PIPlantParams:
    r"""A Prandtl–Ishlinskii actuator in contact with the object (module docstring):
    ``alpha1`` [-], ``alpha2`` [s], ``p`` [µm/mN], ``c_ob`` [mN·s/µm], ``k_ob`` [mN/µm], the
    linear weight ``w0`` and play ``weights`` [µm/V], ``thresholds`` [V], ``eps`` [V] and the
    plays' initial state ``z0`` [V]. Use it as ``LoopParams.plant`` (with a classical
    ``PlantParams`` as ``LoopParams.model``)."""

    alpha1: Array
    alpha2: Array
    p: Array
    c_ob: Array
    k_ob: Array
    w0: Array
    weights: Array
    thresholds: Array
    eps: Array
    z0: Array

    @classmethod
    def create(cls, *, alpha1=1.0, alpha2, p, c_ob, k_ob, w0, weights, thresholds, eps,
               z0=None, dtype=None) -> PIPlantParams:  # fmt: skip
        a = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
        w, r = a(weights), a(thresholds)
        if w.ndim != 1 or w.shape != r.shape:
            raise ValueError("weights and thresholds must be 1-D arrays of the same length")
        z = jnp.zeros_like(w) if z0 is None else a(z0)
        return cls(a(alpha1), a(alpha2), a(p), a(c_ob), a(k_ob), a(w0), w, r, a(eps), z)

    @property
    def d_p(self) -> Array:
        """The static gain $w_0 + \\sum_i w_i$ [µm/V] (the $d_p$ that defines $h$)."""
        return self.w0 + jnp.sum(self.weights, axis=-1)

    def force_coefficients(self) -> PIPlantCoefficients:
        """$a_1 \\ldots a_5$ (SPEC §1 with $d_p$ the static gain) and the plays."""
        d_p = self.d_p
        c = contact_coefficients(self.alpha1, self.alpha2, self.p, self.c_ob, self.k_ob, d_p)
        return PIPlantCoefficients(**c, d_p=d_p, w0=self.w0, weights=self.weights,
                                   thresholds=self.thresholds, eps=self.eps, z0=self.z0)  # fmt: skip


@pytree_dataclass
class BWDriveCoefficients:
    """What the loop's step reads of a ``CreepPlantParams`` or ``TwoPolePlantParams`` plant:
    $a_1 \\ldots a_5$, $d_p = k + a/B$, the Bouc-Wen loop form (``k a g B``), the extra element
    (creep: ``kc``, ``tau_c``; two poles: ``tau1`` = the drive's lag $\\alpha_2$) and ``x0``
    (q, c) or (q, rho1). ``kind`` (static) is "creep" or "two_pole"."""

    a1: Array
    a2: Array
    a3: Array
    a4: Array
    a5: Array
    d_p: Array
    k: Array
    a: Array
    g: Array
    B: Array
    kc: Array
    tau_c: Array
    tau1: Array
    x0: Array
    kind: str = static_field(default="creep")

    n_internal = 2

    def internal_state(self) -> Array:
        return self.x0

    def rates(self, x: Array, u: Array, v: Array) -> tuple[Array, Array]:
        """$(h', x')$ at internal states $x$, voltage $u$ [V] and rate $v$ [V/s]."""
        q, s = x[..., 0], x[..., 1]
        dq = loop_form_rate(q, u, v, self.a, self.g, self.B)
        if self.kind == "creep":
            ds = (self.kc * u - s) / self.tau_c
            dY = self.k * v + dq + ds
        else:  # s = rho1, the drive's first pole; Y = rho1
            ds = (self.k * u + q - s) / self.tau1
            dY = ds
        return self.d_p * v - dY, jnp.stack([dq, ds], axis=-1)


def _bw_drive_coefficients(P, tau_out, kc, tau_c, kind) -> BWDriveCoefficients:
    """The coefficients of a Bouc-Wen drive plant: contact equation with the output pole
    ``tau_out``, $d_p = k + a/B$ (the classical $d_p = k + A$: $h = A u - q$ as there)."""
    d_p = P.k + P.a / P.B
    c = contact_coefficients(P.alpha1, tau_out, P.p, P.c_ob, P.k_ob, d_p)
    return BWDriveCoefficients(**c, d_p=d_p, k=P.k, a=P.a, g=P.g, B=P.B, kc=kc, tau_c=tau_c,
                               tau1=P.alpha2, x0=P.x0, kind=kind)  # fmt: skip


def _bw_drive_create(cls, dtype, x0, **values):
    a = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
    arrays = {k: a(v) for k, v in values.items()}
    z = jnp.zeros(2, dtype=jnp.result_type(arrays["k"])) if x0 is None else a(x0)
    return cls(**arrays, x0=z)


@pytree_dataclass
class CreepPlantParams:
    """Bouc-Wen (loop form ``k a g B``) plus creep ``kc`` [µm/V], ``tau_c`` [s] in series, time
    constant ``alpha2`` [s], in contact with the object (``p c_ob k_ob``); ``x0`` = (q, c)."""

    alpha1: Array
    alpha2: Array
    p: Array
    c_ob: Array
    k_ob: Array
    k: Array
    a: Array
    g: Array
    B: Array
    kc: Array
    tau_c: Array
    x0: Array

    @classmethod
    def create(cls, *, alpha1=1.0, alpha2, p, c_ob, k_ob, k, a, g, B, kc, tau_c, x0=None,
               dtype=None) -> CreepPlantParams:  # fmt: skip
        return _bw_drive_create(cls, dtype, x0, alpha1=alpha1, alpha2=alpha2, p=p,
                                c_ob=c_ob, k_ob=k_ob, k=k, a=a, g=g, B=B, kc=kc, tau_c=tau_c)  # fmt: skip

    def force_coefficients(self) -> BWDriveCoefficients:
        return _bw_drive_coefficients(self, self.alpha2, self.kc, self.tau_c, "creep")


@pytree_dataclass
class TwoPolePlantParams:
    """Bouc-Wen (loop form ``k a g B``) behind two poles: the drive's lag ``alpha2`` [s], then
    the output pole ``tau2`` [s] on which the object acts (``p c_ob k_ob``); ``x0`` = (q, rho1)."""

    alpha1: Array
    alpha2: Array
    tau2: Array
    p: Array
    c_ob: Array
    k_ob: Array
    k: Array
    a: Array
    g: Array
    B: Array
    x0: Array

    @classmethod
    def create(cls, *, alpha1=1.0, alpha2, tau2, p, c_ob, k_ob, k, a, g, B, x0=None,
               dtype=None) -> TwoPolePlantParams:  # fmt: skip
        return _bw_drive_create(cls, dtype, x0, alpha1=alpha1, alpha2=alpha2,
                                tau2=tau2, p=p, c_ob=c_ob, k_ob=k_ob, k=k, a=a, g=g, B=B)  # fmt: skip

    def force_coefficients(self) -> BWDriveCoefficients:
        unused = jnp.ones_like(self.k)  # kc, tau_c: no creep element
        return _bw_drive_coefficients(self, self.tau2, 0.0 * unused, unused, "two_pole")
