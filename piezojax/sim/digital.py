r"""The digital controller as one pure function: what firmware computes once per period (SPEC §5).

A digital controller reads the force sensor once per period, $y_k = f(t_k)$ (plus noise and
delay), with $f^d(t_k)$ and $f^{d\prime}(t_k)$, and holds these, and $v_k$, over
$[t_k, t_k + T_s]$ ("held" measurement, SPEC §5). At each sample ``controller_step``:

1. evaluates $\hat h' = A v_{k-1} - B|v_{k-1}|\hat h - \Gamma v_{k-1}|\hat h| - K_2 (\hat f - y_k)$
   with the previous sample's $v_{k-1}$ (the only rate it knows: this breaks the algebraic loop
   $v \leftrightarrow \hat h'$ at the controller's period, SPEC §5);
2. computes $v_k$ by the law of ``gains.kind`` (``models.controllers.control_law``: ``blf``,
   output feedback; ``pi_ff``; ``smc_ff``) with $e = y_k - f^d(t_k)$ ($\hat f - f^d(t_k)$ with
   ``feedback = "estimate"``), the voltage $u_k$ and the observer's $\hat h$, $\hat\delta$;
3. integrates its own states over the period with ``substeps`` steps of ``method``, every input
   held: the observer (SPEC §2) $\hat f' = -a_1 \hat f + a_2 v_k + a_3 u - a_4 \hat h' - a_5 \hat h
   + \hat\delta - K_1 \varepsilon$, $\hat h' = A v_k - B|v_k|\hat h - \Gamma v_k|\hat h| - K_2
   \varepsilon$, $\hat\delta' = -K_3 \varepsilon$ with $\varepsilon = \hat f - y_k$;
   $(\int e)' = y_k - f^d(t_k)$; and the voltage $u' = v_k$.

It is the one source of truth of the exported C (``piezojax export``): scalars in, scalars out,
no hooks, the substeps a ``lax.scan`` of static length. ``controller_params`` and
``controller_init`` build its arguments from a loop's ``LoopParams`` and ``Scenario``. The
sampled loop with ``measurement = "held"`` (``sim.loop``) calls ``controller_update``, which is
``controller_step`` plus the signals that the loop records. The law ``blf_full_state`` reads the
true plant and cannot run on firmware. Units: mN, V, s (SPEC).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jax import Array

from piezojax._pytree import pytree_dataclass, static_field
from piezojax.models.controllers import ControllerGains, control_law
from piezojax.models.observer import observer_gain
from piezojax.models.params import ForceCoefficients, force_coefficients
from piezojax.models.plant import force_rate, hysteresis_rate
from piezojax.sim.integrate import rk_step, tableau
from piezojax.sim.settings import SimSettings

if TYPE_CHECKING:  # the loop imports this module; its types are for the signatures only
    from piezojax.sim.loop import LoopParams, Scenario

#: The laws a controller on firmware can run (``blf_full_state`` reads the true plant).
DIGITAL_KINDS = ("blf", "pi_ff", "smc_ff")
#: ``ControllerState``'s fields, in order.
STATE_FIELDS = ("u", "f_hat", "h_hat", "delta_hat", "int_e", "v")
#: The signals ``controller_update`` returns beside the state and v_k (``SIGNAL_NAMES``' names).
LAW_SIGNALS = ("h_hat_dot", "sigma1_arg", "sigma1", "sigma2_arg", "sigma2")


@pytree_dataclass
class ControllerParams:
    r"""Everything fixed during a run: the ``model`` the observer and the law assume ($a_1 \ldots
    a_5$, $A$, $B$, $\Gamma$), the observer gain ``K`` (shape (3,)), the law's ``gains``
    (``kind`` and ``feedback`` static), and, static, the substep ``dt`` [s], the number of
    ``substeps`` per period ($T_s = $ ``substeps`` $\cdot$ ``dt``) and the integration
    ``method`` ("dopri5" | "rk4" | "euler")."""

    model: ForceCoefficients
    K: Array
    gains: ControllerGains
    dt: float = static_field()
    substeps: int = static_field()
    method: str = static_field()

    @property
    def Ts(self) -> float:
        """The controller's period [s]."""
        return self.substeps * self.dt


@pytree_dataclass
class ControllerState:
    r"""The controller's state, fixed size, scalars: the voltage ``u`` [V], the observer's
    ``f_hat`` [mN], ``h_hat`` and ``delta_hat`` [mN/s], ``int_e`` = $\int e$ [mN·s], and ``v``
    [V/s], the last $v_k$ (which the next call uses as $v_{k-1}$)."""

    u: Array
    f_hat: Array
    h_hat: Array
    delta_hat: Array
    int_e: Array
    v: Array


def _check_kind(kind: str) -> None:
    if kind not in DIGITAL_KINDS:
        raise ValueError(
            f"controller kind {kind!r} cannot run as a digital controller (blf_full_state reads "
            f"the true plant's h, h' and delta): use one of {', '.join(DIGITAL_KINDS)}"
        )


def check_digital(kind: str, settings: SimSettings) -> None:
    """Raise ``ValueError`` unless a law of ``kind`` can run as a digital controller under
    ``settings``: a law that reads only the measurement, in the sampled mode."""
    _check_kind(kind)
    if settings.mode != "sampled":
        raise ValueError(
            f"the digital controller needs mode = 'sampled', got {settings.mode!r} (the paper "
            "mode's controller reads a plant signal, SPEC §3)"
        )


def params_of(model: ForceCoefficients, K: Array, gains: ControllerGains,
              settings: SimSettings) -> ControllerParams:  # fmt: skip
    """``ControllerParams`` from coefficients already derived (the loop's ``LoopModel``)."""
    return ControllerParams(model=model, K=K, gains=gains, dt=float(settings.dt),
                            substeps=settings.substeps, method=settings.method)  # fmt: skip


def controller_params(params: LoopParams, settings: SimSettings, dtype=None) -> ControllerParams:
    """The digital controller of ``params`` (its ``model``, ``observer`` and ``controller``) at
    the period and substeps of ``settings`` (mode "sampled"; law not ``blf_full_state``).
    ``dtype``: cast every leaf (e.g. ``jnp.float32`` for a single-precision target)."""
    check_digital(params.controller.kind, settings)
    cp = params_of(force_coefficients(params.model), observer_gain(params.observer),
                   params.controller, settings)  # fmt: skip
    if dtype is None:
        return cp
    return jax.tree.map(lambda a: jnp.asarray(a, dtype), cp)


def controller_init(params: LoopParams, scenario: Scenario, settings: SimSettings,
                    dtype=None) -> ControllerState:  # fmt: skip
    """The state at t = 0: the scenario's initial observer estimates, u(0) = 0, ∫e = 0 and
    $v_{-1} = 0$ (as ``sim.loop.init``). ``dtype``: that of the loop (default) or the given."""
    check_digital(params.controller.kind, settings)
    s = scenario
    if dtype is None:
        dtype = jnp.result_type(s.f0, s.h0, params.plant.p)
    a = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    zero = jnp.zeros((), dtype)
    return ControllerState(u=zero, f_hat=a(s.f_hat0), h_hat=a(s.h_hat0),
                           delta_hat=a(s.delta_hat0), int_e=zero, v=zero)  # fmt: skip


def _h_hat_rate(c: ForceCoefficients, hh, v, K2, eps):
    r"""$\hat h' = A v - B|v|\hat h - \Gamma v|\hat h| - K_2 \varepsilon$ (SPEC §2)."""
    return hysteresis_rate(c, hh, v) - K2 * eps


def controller_update(cp: ControllerParams, cs: ControllerState, y, f_ref, f_ref_rate
                      ) -> tuple[ControllerState, Array, dict[str, Array]]:  # fmt: skip
    r"""``controller_step`` and the signals at $t_k$ that a loop records: ``h_hat_dot`` (the
    $\hat h'$ the law used, with $v_{k-1}$) and the saturations' ``sigma1_arg``, ``sigma1``,
    ``sigma2_arg``, ``sigma2`` (zero for the baselines), as ``LAW_SIGNALS``."""
    g, c = cp.gains, cp.model
    _check_kind(g.kind)
    K1, K2, K3 = (cp.K[i] for i in range(3))  # once, outside the substeps: scalars from here
    hh_rate = _h_hat_rate(c, cs.h_hat, cs.v, K2, cs.f_hat - y)
    fb = cs.f_hat if g.feedback == "estimate" else y
    v, aux = control_law(g, c, e=fb - f_ref, f=fb, u=cs.u, h=cs.h_hat, h_rate=hh_rate,
                         delta=cs.delta_hat, f_ref_rate=f_ref_rate, int_e=cs.int_e)  # fmt: skip
    int_e_rate = y - f_ref

    def field(x, _):
        u, fh, hh, dh, _ie = x
        eps = fh - y
        hh_dot = _h_hat_rate(c, hh, v, K2, eps)
        fh_dot = force_rate(c, fh, u, v, hh_dot, hh, dh) - K1 * eps
        return (v, fh_dot, hh_dot, -K3 * eps, int_e_rate), None

    tab = tableau(cp.method)

    def substep(x, _):
        return rk_step(field, x, cp.dt, None, tab)[0], None

    x0 = (cs.u, cs.f_hat, cs.h_hat, cs.delta_hat, cs.int_e)
    (u, fh, hh, dh, ie), _ = jax.lax.scan(substep, x0, None, length=cp.substeps)
    new = ControllerState(u=u, f_hat=fh, h_hat=hh, delta_hat=dh, int_e=ie, v=v)
    return new, v, dict(h_hat_dot=hh_rate, **aux)


def controller_step(cp: ControllerParams, cs: ControllerState, y, f_ref, f_ref_rate
                    ) -> tuple[ControllerState, Array]:  # fmt: skip
    r"""One period of the digital controller (module docstring): at $t_k$ it reads ``y`` =
    $y_k$ [mN], ``f_ref`` = $f^d(t_k)$ [mN], ``f_ref_rate`` = $f^{d\prime}(t_k)$ [mN/s];
    returns the state at $t_k + T_s$ (with ``v`` = $v_k$) and $v_k$ [V/s], held over the period.
    Pure; ``jit``, ``vmap`` and ``grad`` through it; the dtype follows the inputs."""
    new, v, _ = controller_update(cp, cs, y, f_ref, f_ref_rate)
    return new, v


__all__ = [
    "DIGITAL_KINDS",
    "LAW_SIGNALS",
    "STATE_FIELDS",
    "ControllerParams",
    "ControllerState",
    "check_digital",
    "controller_init",
    "controller_params",
    "controller_step",
    "controller_update",
    "params_of",
]
