r"""A NumPy implementation of piezojax's ``paper`` loop, vectorised over a batch of scenarios.

An independent re-implementation of ``closed_loop._paper_step`` (SPEC §3-§5) for the benchmark
(``bench_simulate.py``): the published Simulink loop with Dormand-Prince 5 stages, the one-step
memories $m_h$ (plant $h'$ clipped to ±100) and $m_{\hat h}$ (observer's clipped $\hat h'$), the
±100 clips of the observer's $\hat f'$, $\hat h'$, and the mis-wired controller input "u" = $m_h$.
Output-feedback BLF law (Theorem 3) with the measured force in $e$ and $a_1 f$; no measurement
noise; the reference and disturbance are shared by the batch and evaluated once on the stage
grid, as piezojax's ``hoist`` does. float64 throughout, pure element-wise NumPy (no BLAS).

The arithmetic follows the JAX code operation by operation, so the two agree to rounding
(the benchmark checks max |Δf| on batch 1 before timing).
"""

from __future__ import annotations

import numpy as np

from piezojax.sim.integrate import DOPRI5, Tableau

STATE_NAMES = ("f", "h", "u", "f_hat", "h_hat", "delta_hat", "int_e")


def force_coefficients(P: dict) -> dict:
    """$a_1 \\ldots a_5$, $A$, $B$, $\\Gamma$ from the physical parameters (SPEC §1); values may be
    arrays of shape ``(batch,)``."""
    e2 = P["alpha2"] + P["p"] * P["c_ob"]
    e1 = P["alpha1"] + P["p"] * P["k_ob"]
    return dict(
        a1=e1 / e2,
        a2=P["d_p"] * P["c_ob"] / e2,
        a3=P["d_p"] * P["k_ob"] / e2,
        a4=P["c_ob"] / e2,
        a5=P["k_ob"] / e2,
        A=P["A"],
        B=P["B"],
        Gamma=P["Gamma"],
    )


def observer_gain(theta: float, l_o: float, k_o: float) -> np.ndarray:
    """$K = (3\\theta, 3\\theta^2/l_o, (\\theta^3 + 2 k_o l_o)/l_o)$ (SPEC §2)."""
    return np.array(
        [3.0 * theta, 3.0 * (theta * theta) / l_o, (theta * theta * theta + 2.0 * k_o * l_o) / l_o]
    )


def squdel(t, omega=1.0, kappa=0.09, amplitude=1.0, offset=1.0):
    """The letter's reference $f^d$ and its rate $f^{d\\prime}$ (SPEC §4)."""
    s, c = np.sin(omega * t), np.cos(omega * t)
    value = amplitude * c / np.sqrt(kappa**2 * s * s + c * c) + offset
    d = c * c + kappa**2 * s * s
    rate = -amplitude * kappa**2 * omega * s / (d * np.sqrt(d))
    return value, rate


def paper_disturbance(t, gain=1.0):
    """$\\delta(t) = G[2\\cos t + 1 + 2\\Pi(t - 6) - 2\\Pi(t - 7)]$ (SPEC §4)."""

    def pulse(x):
        return np.where((x >= -0.5) & (x < 0.5), 1.0, 0.0)

    return gain * (2.0 * np.cos(t) + 1.0 + (2.0 * pulse(t - 6.0) - 2.0 * pulse(t - 7.0)))


def stage_grid(n_steps: int, dt: float, tab: Tableau = DOPRI5) -> np.ndarray:
    """Stage times $t = (n + c_i)\\Delta t$, shape ``(n_steps + 1, stages)``."""
    n = np.arange(n_steps + 1, dtype=float)
    return (n[:, None] + 0.0 + np.asarray(tab.c)[None, :]) * dt


def saturation(s, L, M):
    """$\\sigma_{L,M}$ of SPEC §3 (tanh form)."""
    c = np.pi / (2.0 * (M - L))
    a = np.abs(s)
    return np.where(a <= L, s, np.sign(s) * (L + np.tanh(c * (a - L)) / c))


def simulate_paper(
    plant: dict,
    model: dict,
    K: np.ndarray,
    gains: dict,
    x0: dict,
    t_end: float = 10.0,
    dt: float = 1e-3,
    clip: float = 100.0,
    tab: Tableau = DOPRI5,
    save: tuple[str, ...] = ("f", "e", "u"),
) -> dict[str, np.ndarray]:
    """Run the paper loop for a batch; return the ``save`` signals, shape ``(n_steps + 1, batch)``.

    ``plant`` / ``model``: force coefficients (``force_coefficients``), each value a scalar or a
    ``(batch,)`` array; ``K`` the observer gain; ``gains`` the BLF gains ``l k1 k2 L1 M1 L2 M2``;
    ``x0`` the initial ``f h f_hat h_hat delta_hat`` (scalars or arrays, broadcast to the batch).
    Signals available: ``f e u h f_hat h_hat delta_hat``.
    """
    n_steps = int(round(t_end / dt))
    batch = max(np.size(v) for v in list(plant.values()) + list(x0.values()))
    t = stage_grid(n_steps, dt, tab)
    f_ref, f_ref_rate = squdel(t)
    delta = paper_disturbance(t)
    p, m, g = plant, model, gains
    K0, K1, K2 = (float(k) for k in K)
    l2 = g["l"] * g["l"]
    floor = 1e-12 * g["l"] * g["l"]
    neg_k2 = -g["k2"]
    neg_pa1, neg_ma1 = -p["a1"], -m["a1"]

    def full(x):
        return np.broadcast_to(np.asarray(x, dtype=float), (batch,)).copy()

    z = [full(x0["f"]), full(x0["h"]), full(0.0), full(x0["f_hat"]), full(x0["h_hat"]),
         full(x0["delta_hat"]), full(0.0)]  # fmt: skip
    m_h, m_hh = full(0.0), full(0.0)
    alive = np.ones(batch, dtype=bool)
    out = {k: np.empty((n_steps + 1, batch)) for k in save}

    def field(x, i, n):
        f, h, u, fh, hh, dh, ie = x
        fr, frr, d = f_ref[n, i], f_ref_rate[n, i], delta[n, i]
        y = f + 0.0
        e = y - fr
        ff = m["a1"] * y - m["a3"] * m_h + m["a4"] * m_hh + m["a5"] * hh + frr
        gap = l2 - e * e
        arg1 = -gap * g["k1"] * e
        small = np.abs(gap) < floor
        safe_gap = np.where(small, np.where(gap < 0, -floor, floor), gap)
        arg2 = neg_k2 * (e / safe_gap)
        s1 = saturation(arg1, g["L1"], g["M1"])
        s2 = saturation(arg2, g["L2"], g["M2"])
        v = (s1 + s2 + ff - dh) / m["a2"]
        av = np.abs(v)
        h_dot = p["A"] * v - p["B"] * av * h - p["Gamma"] * v * np.abs(h)
        f_dot = neg_pa1 * f + p["a2"] * v + p["a3"] * u - p["a4"] * m_h - p["a5"] * h + d
        eps = fh - y
        hh_dot = np.clip(
            m["A"] * v - m["B"] * av * hh - m["Gamma"] * v * np.abs(hh) - K1 * eps, -clip, clip
        )
        fh_dot = np.clip(
            neg_ma1 * fh + m["a2"] * v + m["a3"] * u - m["a4"] * m_hh - m["a5"] * hh + dh
            - K0 * eps,
            -clip,
            clip,
        )  # fmt: skip
        dz = [f_dot, h_dot, v, fh_dot, hh_dot, -K2 * eps, e]
        return dz, e, h_dot, hh_dot

    names = {"f": 0, "h": 1, "u": 2, "f_hat": 3, "h_hat": 4, "delta_hat": 5, "int_e": 6}
    with np.errstate(all="ignore"):
        for n in range(n_steps + 1):
            ks = []
            for i in range(tab.stages):
                xi = z
                terms = [(a, k) for a, k in zip(tab.a[i], ks, strict=True) if a != 0.0]
                if terms:
                    xi = []
                    for c in range(7):
                        acc = terms[0][0] * terms[0][1][c]
                        for a, k in terms[1:]:
                            acc = acc + a * k[c]
                        xi.append(z[c] + dt * acc)
                k, e, h_dot0, hh_dot0 = field(xi, i, n)
                if i == 0:
                    for key in save:
                        out[key][n] = e if key == "e" else z[names[key]]
                    mem = (np.clip(h_dot0, -clip, clip), hh_dot0)
                    if n == n_steps:
                        break
                ks.append(k)
            if n == n_steps:
                break
            z_new = []
            for c in range(7):
                acc = None
                for b, k in zip(tab.b, ks, strict=True):
                    if b != 0.0:
                        acc = b * k[c] if acc is None else acc + b * k[c]
                z_new.append(z[c] + dt * acc)
            ok = alive & np.isfinite(mem[0]) & np.isfinite(mem[1])
            for c in range(7):
                ok &= np.isfinite(z_new[c])
            z = [np.where(ok, zn, zo) for zn, zo in zip(z_new, z, strict=True)]
            m_h = np.where(ok, mem[0], m_h)
            m_hh = np.where(ok, mem[1], m_hh)
            alive = ok
    return out


def simulate_paper_solve_ivp(
    plant: dict,
    model: dict,
    K: np.ndarray,
    gains: dict,
    x0: dict,
    t_end: float = 10.0,
    dt: float = 1e-3,
    clip: float = 100.0,
    rtol: float = 1e-8,
    atol: float = 1e-10,
) -> dict[str, np.ndarray]:
    """The same sampled-data loop for one scenario, each 1 ms step integrated by
    ``scipy.integrate.solve_ivp`` (RK45, adaptive, ``rtol``/``atol``) with the memories $m_h$,
    $m_{\\hat h}$ held over the step and updated from the derivatives at its start, exactly as the
    paper loop; the signals are evaluated at the solver's own times (not hoisted).

    Returns ``f``, ``e``, ``u`` on the sample grid, shape ``(n_steps + 1,)``.
    """
    import math

    from scipy.integrate import solve_ivp

    p = {k: float(np.ravel(v)[0]) for k, v in plant.items()}
    m = {k: float(np.ravel(v)[0]) for k, v in model.items()}
    g = {k: float(v) for k, v in gains.items()}
    K0, K1, K2 = (float(k) for k in K)
    l2 = g["l"] * g["l"]
    floor = 1e-12 * g["l"] * g["l"]

    def sat(s, L, M):
        c = math.pi / (2.0 * (M - L))
        a = abs(s)
        return s if a <= L else math.copysign(L + math.tanh(c * (a - L)) / c, s)

    def clipf(x):
        return min(max(x, -clip), clip)

    def rates(t, x, m_h, m_hh):
        f, h, u, fh, hh, dh, ie = x
        s, c = math.sin(t), math.cos(t)
        fr = c / math.sqrt(0.09**2 * s * s + c * c) + 1.0
        d2 = c * c + 0.09**2 * s * s
        frr = -(0.09**2) * s / (d2 * math.sqrt(d2))
        pulse = (2.0 if 5.5 <= t < 6.5 else 0.0) - (2.0 if 6.5 <= t < 7.5 else 0.0)
        delta = 2.0 * c + 1.0 + pulse
        e = f - fr
        ff = m["a1"] * f - m["a3"] * m_h + m["a4"] * m_hh + m["a5"] * hh + frr
        gap = l2 - e * e
        safe_gap = gap if abs(gap) >= floor else math.copysign(floor, gap)
        s1 = sat(-gap * g["k1"] * e, g["L1"], g["M1"])
        s2 = sat(-g["k2"] * (e / safe_gap), g["L2"], g["M2"])
        v = (s1 + s2 + ff - dh) / m["a2"]
        h_dot = p["A"] * v - p["B"] * abs(v) * h - p["Gamma"] * v * abs(h)
        f_dot = -p["a1"] * f + p["a2"] * v + p["a3"] * u - p["a4"] * m_h - p["a5"] * h + delta
        eps = fh - f
        hh_dot = clipf(m["A"] * v - m["B"] * abs(v) * hh - m["Gamma"] * v * abs(hh) - K1 * eps)
        fh_dot = clipf(-m["a1"] * fh + m["a2"] * v + m["a3"] * u - m["a4"] * m_hh - m["a5"] * hh
                       + dh - K0 * eps)  # fmt: skip
        return [f_dot, h_dot, v, fh_dot, hh_dot, -K2 * eps, e], e, h_dot, hh_dot

    n_steps = int(round(t_end / dt))
    x = np.array([x0["f"], x0["h"], 0.0, x0["f_hat"], x0["h_hat"], x0["delta_hat"], 0.0], float)
    m_h = m_hh = 0.0
    out = {k: np.empty(n_steps + 1) for k in ("f", "e", "u")}
    for n in range(n_steps + 1):
        t0 = n * dt
        _, e, h_dot, hh_dot = rates(t0, x, m_h, m_hh)
        out["f"][n], out["e"][n], out["u"][n] = x[0], e, x[2]
        if n == n_steps:
            break
        sol = solve_ivp(
            lambda t, xx, a=m_h, b=m_hh: rates(t, xx, a, b)[0],
            (t0, t0 + dt),
            x,
            method="RK45",
            rtol=rtol,
            atol=atol,
        )
        x = sol.y[:, -1]
        m_h, m_hh = clipf(h_dot), hh_dot
    return out
