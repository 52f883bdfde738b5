r"""Tolerances for results that two programs compute from the same equations: rounding only.

Two compiled programs (batched and not, another but equivalent arrangement of the model, a
buffer that is not used, another XLA fusion) evaluate the same operations in another way:
XLA may contract a multiply-add into an FMA in one and not the other, sum in another order, or
use the vectorised rather than the scalar code of a transcendental. Each such choice moves a
result by at most an ulp or two of its largest term, and by the width of the machine's vectors
(AVX-512 or not) which of them XLA takes differs; no equality test between two programs may
depend on it.

The bound used here: per step, each of the integrator's ``stages`` evaluations of the
right-hand side changes by at most ``ulps`` (default 4: two for the contraction or ordering of
a term larger than the signal, i.e. cancellation, two for a transcendental) ulps of the
signal's scale max|x|; a stable loop does not amplify a perturbation, so over ``steps`` steps
these add at most linearly:

$$ |x_a - x_b| \le \text{steps} \cdot \text{stages} \cdot \text{ulps} \cdot \varepsilon
   \cdot \max|x|. $$

A derivative (forward sensitivities against the reverse pass, batched against one) is the
same bound on its own scale with ``ulps = DERIVATIVE_ULPS`` = 16: a stage's tangent or adjoint
has about three times the operations of its value (the product and chain rules), which the two
modes order differently, and the gradient of a loss sums terms of either sign over the
trajectory.

Linear accumulation of the worst case at every step is itself the safety factor (rounding
errors take either sign, and a stable loop damps them), while a model or wiring that differs
anywhere by more than ~1e-9 relative exceeds the bound. A run that breaks the barrier is not
stable: a perturbation grows there, and a comparison of such a run multiplies the bound by the
growth it measures (``test_sweep.test_reproduce_matches_the_row``).
"""

import numpy as np

from piezojax.sim.integrate import tableau

#: ulps per stage and step of a derivative (module docstring)
DERIVATIVE_ULPS = 16


def rounding_atol(reference, settings=None, *, steps=None, stages=None, ulps=4):
    """Absolute tolerance on a signal (array) or scalar ``reference`` computed by two programs
    over ``settings.n_steps`` steps of ``settings.method`` (or explicit ``steps``, ``stages``):
    ``steps * stages * ulps * eps * max|reference|`` (module docstring)."""
    if settings is not None:
        steps, stages = settings.n_steps, tableau(settings.method).stages
    ref = np.asarray(reference)
    eps = np.finfo(ref.dtype if ref.dtype.kind == "f" else float).eps
    return steps * stages * ulps * eps * float(np.max(np.abs(ref), initial=0.0))


def rounding_rtol(settings=None, *, steps=None, stages=None, ulps=4):
    """The relative form, for a quantity whose scale is its own size (a maximum of |x|, a
    norm of the trajectory): ``steps * stages * ulps * eps``."""
    return rounding_atol(1.0, settings, steps=steps, stages=stages, ulps=ulps)


def derivative_atol(reference, settings=None, *, steps=None, stages=None):
    """``rounding_atol`` of a derivative: ``DERIVATIVE_ULPS`` per stage and step."""
    return rounding_atol(reference, settings, steps=steps, stages=stages, ulps=DERIVATIVE_ULPS)
