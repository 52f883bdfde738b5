"""An independent plain-Python/SciPy implementation of the ``sampled`` loop (SPEC §5), shared by
the tests: at each sample $t_k = k T_s$ the controller reads the measurement, $u$ and the
observer, evaluates $\\hat h'$ with the previous sample's $v_{k-1}$ (0 at $k = 0$), computes
$v_k$ and holds it; plant and observer are then integrated by ``scipy.integrate.solve_ivp``
(DOP853, rtol = atol = 1e-12) on $[t_k, t_k + T_s]$ with the signals as continuous functions
of t. With a sensor delay of d samples the measurement is $y_k = f(t_{k-d})$ ($f_0$ for k < d),
held over the interval for the controller, the observer's innovation and $\\int e$."""

import math

import numpy as np
from scipy.integrate import solve_ivp

from piezojax import observer_gain

SINES = dict(amplitudes=(0.5, 0.3), omegas=(2.0, 5.0), phases=(0.1, 0.4), offset=1.0)


def _coefficients(P):
    d = {k: float(getattr(P, k)) for k in ("alpha1", "alpha2", "d_p", "p", "c_ob", "k_ob")}
    e2 = d["alpha2"] + d["p"] * d["c_ob"]
    e1 = d["alpha1"] + d["p"] * d["k_ob"]
    return dict(a1=e1 / e2, a2=d["d_p"] * d["c_ob"] / e2, a3=d["d_p"] * d["k_ob"] / e2,
                a4=d["c_ob"] / e2, a5=d["k_ob"] / e2, A=float(P.A), B=float(P.B),
                G=float(P.Gamma))  # fmt: skip


def _bouc_wen(c, h, v):
    return c["A"] * v - c["B"] * abs(v) * h - c["G"] * v * abs(h)


def _sat(s, L, M):
    if abs(s) <= L:
        return s
    c = math.pi / (2 * (M - L))
    return math.copysign(L + math.tanh(c * (abs(s) - L)) / c, s)


def _squdel(t, kappa=0.09):
    s, c = math.sin(t), math.cos(t)
    d = c * c + kappa**2 * s * s
    return c / math.sqrt(d) + 1.0, -(kappa**2) * s / (d * math.sqrt(d))


def _sines(t):
    a, w, p = SINES["amplitudes"], SINES["omegas"], SINES["phases"]
    return SINES["offset"] + sum(
        ai * math.sin(wi * t + pi) for ai, wi, pi in zip(a, w, p, strict=True)
    )


def _paper_disturbance(t, t_mid, G=1.0):
    """SPEC §4 with the pulse level of the interval that contains ``t_mid`` (the jumps are on
    the sample grid, so within an interval the disturbance is the smooth $G(2\\cos t + 1)$ plus
    a constant)."""
    level = 2.0 if 5.5 <= t_mid < 6.5 else (-2.0 if 6.5 <= t_mid < 7.5 else 0.0)
    return G * (2 * math.cos(t) + 1 + level)


def sampled_reference(params, disturbance, z0, Ts, n_samples, delay=None, plant=None):
    """States at $t_k$, $k = 0 \\ldots$ ``n_samples``, and the held $v_k$; ``disturbance(t,
    t_mid)``; the reference is the nominal squdel. ``delay=None``: the observer sees the
    continuous f between samples (the undelayed loop); an integer d: the held $f(t_{k-d})$.
    ``plant``: ``(coefficients, rate)`` of a true plant with internal states appended to the
    seven (``rate(x, u, v) -> (h', x')``), instead of ``params.plant``'s Bouc-Wen."""
    cp = _coefficients(params.plant) if plant is None else plant[0]
    cm = _coefficients(params.model)
    g = {k: float(getattr(params.controller, k)) for k in ("l", "k1", "k2", "L1", "M1", "L2", "M2")}
    K1, K2, K3 = (float(x) for x in observer_gain(params.observer))
    z = np.array(z0, dtype=float)
    v_prev = 0.0
    zs, vs = [z.copy()], []
    for k in range(n_samples):
        tk = k * Ts
        f, h, u, fh, hh, dh, ie = z[:7]
        y = f if delay is None else zs[max(k - delay, 0)][0]
        fd, fd_rate = _squdel(tk)
        e, eps = y - fd, fh - y
        hh_rate = _bouc_wen(cm, hh, v_prev) - K2 * eps  # with v_{k-1}: breaks the loop
        gap = g["l"] ** 2 - e * e
        s1 = _sat(-gap * g["k1"] * e, g["L1"], g["M1"])
        s2 = _sat(-g["k2"] * e / gap, g["L2"], g["M2"])
        ff = cm["a1"] * y - cm["a3"] * u + cm["a4"] * hh_rate + cm["a5"] * hh + fd_rate
        v = (s1 + s2 + ff - dh) / cm["a2"]
        t_mid = tk + 0.5 * Ts

        def rhs(t, s, v=v, t_mid=t_mid, y_held=y):
            f, h, u, fh, hh, dh, ie = s[:7]
            y = f if delay is None else y_held
            if plant is None:
                h_rate, x_rate = _bouc_wen(cp, h, v), []
            else:
                h_rate, x_rate = plant[1](s[7:], u, v)
            eps = fh - y
            hh_rate = _bouc_wen(cm, hh, v) - K2 * eps
            return [
                -cp["a1"] * f + cp["a2"] * v + cp["a3"] * u - cp["a4"] * h_rate - cp["a5"] * h
                + disturbance(t, t_mid),
                h_rate,
                v,
                -cm["a1"] * fh + cm["a2"] * v + cm["a3"] * u - cm["a4"] * hh_rate - cm["a5"] * hh
                + dh - K1 * eps,
                hh_rate,
                -K3 * eps,
                y - _squdel(t)[0],
                *x_rate,
            ]  # fmt: skip

        sol = solve_ivp(rhs, (tk, tk + Ts), z, method="DOP853", rtol=1e-12, atol=1e-12)
        assert sol.success, sol.message
        z = sol.y[:, -1]
        v_prev = v
        zs.append(z.copy())
        vs.append(v)
    return np.array(zs), np.array(vs)
