r"""How a gradient of a simulation is computed: an argument, as diffrax's ``adjoint=``.

``simulate(..., gradient=...)`` and ``online_metrics(..., gradient=...)`` take one of

``Reverse(remat=True, checkpoint=False)``
    The reverse pass. ``remat`` recomputes each step from its start state in the backward pass
    instead of storing the step's intermediate values (``jax.checkpoint`` around the step: far
    fewer numbers stored per step, and on XLA:CPU a cheaper gradient); ``checkpoint``
    (for long horizons) also checkpoints blocks of about $\sqrt N$ steps, so that reverse mode
    stores $O(\sqrt N)$ loop states instead of $N$, for one more forward pass.
``ForwardSensitivity(max_scalars=None, width=None, fallback=Reverse())``
    A derivative with respect to at most ``max_scalars`` input scalars (counted per simulation,
    inside ``vmap``) is computed by forward sensitivities, one forward pass that carries one
    tangent per scalar, and reverse mode transposes only the resulting Jacobian of the outputs
    (``piezojax.gradients.sensitivity``); more scalars still take them while (scalars) x (batch)
    is at most ``width`` and their Jacobian at most 2^24 numbers, the batch being the product
    of the ``vmap`` sizes around the call that the rule sees (a ``vmap`` of a ``jit``-ed
    function that calls ``simulate`` counts as 1). Beyond, the reverse pass ``fallback``. A
    limit left ``None`` is ``Auto``'s for the loop mode.
``Auto()`` (the default)
    Forward sensitivities for at most 4 scalars, or more within a width of 128 (8 where
    XLA:CPU's small-loop kernels are on, ``piezojax.use_small_loops``: the loop of one
    scenario is then one kernel, where a tangent costs its arithmetic and the reverse pass wins
    sooner), in the paper mode; the reverse pass in the sampled mode, where forward
    sensitivities were slower in every benchmarked case. The reverse pass rematerialises each
    step. Why these numbers: docs/performance.md; the tables: benchmarks/RESULTS.md.

Every strategy gives the same derivatives (to rounding, tested); they differ in time and memory.
A strategy is static (hashable, part of the compilation's key), and ``resolve`` turns it into
the ``Plan`` the scan driver follows, once per call, for the call's ``SimSettings``; the one
input from outside the arguments, whether the small-loop kernels are on, is read in one place,
``small_loops``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import numpy as np

from piezojax._xla import flags as xla_flags
from piezojax.gradients.sensitivity import forward_sensitive

#: Auto's limits in the paper mode: (max_scalars, width), and the width with the small-loop kernels
PAPER_MAX_SCALARS, PAPER_WIDTH, PAPER_WIDTH_SMALL_LOOPS = 4, 128, 8


def _count(name: str, value, optional: bool = True) -> int | None:
    """``value`` as an int >= 0 (``None`` kept where ``optional``), or a ``ValueError`` that
    names ``name``."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    return int(value)


@dataclasses.dataclass(frozen=True)
class Plan:
    """A strategy resolved for one simulation: whether each step is rematerialised (``remat``),
    whether blocks of steps are checkpointed (``checkpoint``), and the forward-sensitivity
    limits (``max_scalars``, ``width``; both 0: the reverse pass only)."""

    remat: bool
    checkpoint: bool
    max_scalars: int
    width: int

    def forward_program(self) -> Plan:
        """The plan of the forward-sensitivity pass's program: no rematerialisation (forward
        mode has no use for it, and wants the stage derivatives' tangents barred) and no
        checkpoints (the values are the same)."""
        return dataclasses.replace(self, remat=False, checkpoint=False)


@dataclasses.dataclass(frozen=True)
class Reverse:
    """The reverse pass. ``remat`` recomputes each step from its start state in the backward
    pass instead of storing the step's intermediate values; ``checkpoint`` (for long horizons)
    also checkpoints blocks of about $\\sqrt N$ steps, so that reverse mode stores $O(\\sqrt N)$
    loop states instead of $N$, for one more forward pass. Configuration keys: ``[simulation]
    remat_step`` and ``checkpoint``."""

    remat: bool = True
    checkpoint: bool = False

    def __post_init__(self):
        for name in ("remat", "checkpoint"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"Reverse.{name} must be True or False, got {getattr(self, name)!r}"
                )

    def resolve(self, settings, small_loops: bool) -> Plan:
        return Plan(remat=self.remat, checkpoint=self.checkpoint, max_scalars=0, width=0)


@dataclasses.dataclass(frozen=True)
class ForwardSensitivity:
    """Forward sensitivities: a derivative with respect to at most ``max_scalars`` input scalars
    (per simulation, inside ``vmap``), or more while (scalars) x (batch) is at most ``width``, is
    one forward pass carrying one tangent per scalar, and reverse mode transposes only the
    Jacobian of the outputs; beyond, the reverse pass ``fallback``. A limit left ``None`` is
    ``Auto``'s for the loop mode. Configuration keys: ``[simulation] forward_sensitivity_max``
    and ``forward_sensitivity_width``."""

    max_scalars: int | None = None
    width: int | None = None
    fallback: Reverse = Reverse()

    def __post_init__(self):
        for name in ("max_scalars", "width"):
            object.__setattr__(
                self, name, _count(f"ForwardSensitivity.{name}", getattr(self, name))
            )
        if not isinstance(self.fallback, Reverse):
            raise ValueError(
                f"ForwardSensitivity.fallback must be a Reverse, got {self.fallback!r}"
            )

    def resolve(self, settings, small_loops: bool) -> Plan:
        auto = Auto().resolve(settings, small_loops)
        m = auto.max_scalars if self.max_scalars is None else self.max_scalars
        w = auto.width if self.width is None else self.width
        return dataclasses.replace(self.fallback.resolve(settings, small_loops), max_scalars=m,
                                   width=w)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Auto:
    """The default: in the paper mode, forward sensitivities for at most 4 scalars, or more
    within a width of 128 (8 where XLA:CPU's small-loop kernels are on); in the sampled mode the
    reverse pass; each step rematerialised. Resolved once per call from the settings and from
    whether the small-loop kernels are on ([performance](performance.md) says why)."""

    def resolve(self, settings, small_loops: bool) -> Plan:
        if settings.mode != "paper":
            return Plan(remat=True, checkpoint=False, max_scalars=0, width=0)
        width = PAPER_WIDTH_SMALL_LOOPS if small_loops else PAPER_WIDTH
        return Plan(remat=True, checkpoint=False, max_scalars=PAPER_MAX_SCALARS, width=width)


Strategy = Reverse | ForwardSensitivity | Auto
STRATEGIES = (Reverse, ForwardSensitivity, Auto)


def small_loops() -> bool:
    """Whether XLA:CPU's small-loop kernels are on in this process (``XLA_FLAGS``,
    ``piezojax._xla.flags.small_loops_active``): the one outside input of ``Auto``'s rule."""
    return xla_flags.small_loops_active()


def resolve(gradient: Strategy, settings) -> Plan:
    """The ``Plan`` of ``gradient`` for ``settings`` (a ``SimSettings``), with the small-loop
    state read now (``small_loops``). What the scan driver calls, once per simulation."""
    if not isinstance(gradient, STRATEGIES):
        raise TypeError(
            "gradient must be piezojax.gradients.Reverse(...), ForwardSensitivity(...) or "
            f"Auto(), got {gradient!r}"
        )
    return gradient.resolve(settings, small_loops())


def with_sensitivities(impl: Callable, plan: Plan, compiled: Callable | None = None, **kw):
    """``partial(compiled or impl, plan=plan, **kw)``, differentiated as ``plan`` says: by
    forward sensitivities within its limits (``sensitivity.forward_sensitive``), whose program is
    ``impl`` under ``plan.forward_program()``, else by the reverse pass through ``impl`` under
    ``plan``, arranged for the perturbed inputs (``impl(..., live=...)``: one bool per leaf of
    the arguments). ``compiled`` (a ``jit`` of ``impl``) gives the value, so that the custom
    JVP sees the ``vmap``-s around the call."""
    run = functools.partial(compiled or impl, plan=plan, **kw)
    forward = functools.partial(impl, plan=plan.forward_program(), **kw)

    def plain(live):
        return functools.partial(impl, plan=plan, live=live, **kw)

    return forward_sensitive(run, plan.max_scalars, forward, width=plan.width, jvp_for=plain)


def from_settings(checkpoint: bool = False, remat_step: bool = True,
                  forward_sensitivity_max: int | None = None,
                  forward_sensitivity_width: int | None = None) -> Strategy:  # fmt: skip
    """The strategy of the ``[simulation]`` keys ``checkpoint``, ``remat_step``,
    ``forward_sensitivity_max`` and ``forward_sensitivity_width`` (their defaults: ``Auto()``).
    ``checkpoint`` takes the reverse pass whatever the limits say; both limits 0 is the reverse
    pass; a limit left ``None`` is the mode's default. A bad count raises a ``ValueError``
    naming ``simulation.<key>``."""
    m = _count("simulation.forward_sensitivity_max", forward_sensitivity_max)
    w = _count("simulation.forward_sensitivity_width", forward_sensitivity_width)
    for name, value in (("checkpoint", checkpoint), ("remat_step", remat_step)):
        if not isinstance(value, bool):
            raise ValueError(f"simulation.{name} must be true or false, got {value!r}")
    if checkpoint or (m == 0 and w == 0):
        return Reverse(remat=remat_step, checkpoint=checkpoint)
    if m is None and w is None and remat_step:
        return Auto()
    return ForwardSensitivity(m, w, fallback=Reverse(remat=remat_step))


__all__ = ["Auto", "ForwardSensitivity", "Plan", "Reverse", "Strategy", "from_settings",
           "resolve", "small_loops", "with_sensitivities"]  # fmt: skip
