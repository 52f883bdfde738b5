"""The paper mode reproduces every published curve of the nominal run (supplementary Figs. 1-4, 6;
``shared/data/published_curves``), and the un-mis-wired loop does not (SPEC §3, §5).

An independent plain-Python implementation of the published loop (SPEC §5: one-step memories of
the clipped plant h' and observer h-hat', ±100 clips on the observer's rates, DOPRI5 with v
re-evaluated at every stage) with a switch for the controller's "u" input checks the JAX paper
mode, and shows that the correctly wired loop (the voltage u) misses Fig. 2 by about 0.12 mN.
"""

import math

import numpy as np
import pytest
from rounding import rounding_atol

from piezojax import (
    LoopParams,
    PaperDisturbance,
    Scenario,
    SimSettings,
    Squdel,
    force_coefficients,
    observer_gain,
    parameter_set,
    simulate,
)
from piezojax.sim.integrate import DOPRI5


@pytest.fixture(scope="module")
def nominal():
    params = LoopParams.create(parameter_set(1))
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    traj = simulate(params, sc, SimSettings())
    return params, {k: np.asarray(v) for k, v in traj.signals.items()}


def _curves(S, params):
    n = len(S["t"])
    g = params.controller
    const = lambda x: np.full(n, float(x))  # noqa: E731
    return dict(
        f=S["f"], fhat=S["f_hat"], h=S["h"], hhat=S["h_hat"], fd=S["f_ref"], delta=S["delta"],
        e=S["e"], u=S["u"], dhat=S["delta_hat"], sigma1=S["sigma1"], arg_sigma1=S["sigma1_arg"],
        sigma2=S["sigma2"], arg_sigma2=S["sigma2_arg"], fhat_minus_f=S["f_hat"] - S["f"],
        hhat_minus_h=S["h_hat"] - S["h"], dhat_minus_delta=S["delta_hat"] - S["delta"],
        l_pos=const(g.l), l_neg=const(-g.l), M1_pos=const(g.M1), M1_neg=const(-g.M1),
        M2_pos=const(g.M2), M2_neg=const(-g.M2),
    )  # fmt: skip


PANELS = ["fig1_panel1", "fig1_panel2", "fig2_panel1", "fig3_panel1", "fig3_panel2",
          "fig4_panel1", "fig4_panel2", "fig4_panel3", "fig4_panel4", "fig6_panel1",
          "fig6_panel2"]  # fmt: skip


@pytest.mark.parametrize("panel", PANELS)
def test_paper_mode_matches_published_curves(panel, nominal, shared_data):
    params, S = nominal
    mine = _curves(S, params)
    d = np.load(shared_data / "published_curves" / f"{panel}.npz")
    span = float(np.ptp(d["ylim"]))
    signals = [k[2:] for k in d.files if k.startswith("y_")]
    assert signals
    for sig in signals:
        idx = d[f"idx_{sig}"]
        ok = idx >= 0
        assert ok.sum() > 0.9 * ok.size
        err = np.abs(mine[sig][idx[ok]] - d[f"y_{sig}"][ok])
        # The curves were read back from vector graphics whose coordinates carry ~1e-7 of the
        # axis span (float32-like): the constant lines drawn at exactly known values (±l, ±M1,
        # ±M2) deviate by up to 8.4e-8 of the span. Measured here: 2.6e-8 ... 1.2e-7 of the span
        # for every curve (absolute 2e-8 ... 2e-5). Bound: 3e-7 of the span, i.e. 1.2e-6 mN on
        # Fig. 1's force, 5e-5 on sigma2's 164-wide axis (the README's "1e-5 or better" is met
        # everywhere but on that axis, where 1e-5 is 6e-8 of the span).
        assert err.max() <= 3e-7 * span, (sig, err.max(), span)


# --- an independent implementation of the published loop -------------------------------------


def _paper_reference(params, wiring, n_steps=10_000, dt=1e-3, clip=100.0):
    """Force of the published loop at every sample; ``wiring`` "published" (the controller's
    "u" reads the delayed clipped plant h', SPEC §3) or "voltage" (it reads u)."""
    c = force_coefficients(params.plant)
    a1, a2, a3, a4, a5 = (float(getattr(c, n)) for n in ("a1", "a2", "a3", "a4", "a5"))
    A, B, G = float(c.A), float(c.B), float(c.Gamma)
    K1, K2, K3 = (float(x) for x in observer_gain(params.observer))
    g = {n: float(getattr(params.controller, n)) for n in ("l", "k1", "k2", "L1", "M1", "L2", "M2")}
    cl = lambda x: min(max(x, -clip), clip)  # noqa: E731
    bw = lambda h, v: A * v - B * abs(v) * h - G * v * abs(h)  # noqa: E731

    def sat(s, L, M):
        if abs(s) <= L:
            return s
        k = math.pi / (2 * (M - L))
        return math.copysign(L + math.tanh(k * (abs(s) - L)) / k, s)

    def signals(t):
        s, co = math.sin(t), math.cos(t)
        q = co * co + 0.09**2 * s * s
        pulse = 2.0 if 5.5 <= t < 6.5 else (-2.0 if 6.5 <= t < 7.5 else 0.0)
        return co / math.sqrt(q) + 1, -(0.09**2) * s / (q * math.sqrt(q)), 2 * co + 1 + pulse

    z = [1.5, 2.0, 0.0, 0.0, 0.0, 0.0]  # f, h, u, f_hat, h_hat, delta_hat
    m_h = m_hh = 0.0
    out = [z[0]]
    for n in range(n_steps):
        ks = []
        for i in range(6):
            zi = [
                z[j] + dt * sum(a * k[j] for a, k in zip(DOPRI5.a[i], ks, strict=True))
                for j in range(6)
            ]
            f, h, u, fh, hh, dh = zi
            fd, fd_rate, delta = signals((n + DOPRI5.c[i]) * dt)
            e = f - fd
            gap = g["l"] ** 2 - e * e
            s1 = sat(-gap * g["k1"] * e, g["L1"], g["M1"])
            s2 = sat(-g["k2"] * e / gap, g["L2"], g["M2"])
            u_in = m_h if wiring == "published" else u
            v = (s1 + s2 + a1 * f - a3 * u_in + a4 * m_hh + a5 * hh + fd_rate - dh) / a2
            eps = fh - f
            h_dot = bw(h, v)
            hh_dot = cl(bw(hh, v) - K2 * eps)
            k = [
                -a1 * f + a2 * v + a3 * u - a4 * m_h - a5 * h + delta,
                h_dot,
                v,
                cl(-a1 * fh + a2 * v + a3 * u - a4 * m_hh - a5 * hh + dh - K1 * eps),
                hh_dot,
                -K3 * eps,
            ]
            if i == 0:
                mem = (cl(h_dot), hh_dot)
            ks.append(k)
        z = [z[j] + dt * sum(b * k[j] for b, k in zip(DOPRI5.b, ks, strict=True)) for j in range(6)]
        m_h, m_hh = mem
        out.append(z[0])
    return np.array(out)


@pytest.fixture(scope="module")
def references(nominal):
    params, _ = nominal
    return {w: _paper_reference(params, w) for w in ("published", "voltage")}


def test_independent_paper_loop_agrees_with_paper_mode(nominal, references):
    _, S = nominal
    # the same arithmetic, in Python floats and in XLA: rounding of 1e4 dopri5 steps
    # (rounding.rounding_atol)
    np.testing.assert_allclose(references["published"], S["f"], rtol=0,
                               atol=rounding_atol(S["f"], SimSettings()))  # fmt: skip


def test_voltage_wiring_does_not_match_fig2(nominal, references, shared_data):
    d = np.load(shared_data / "published_curves" / "fig2_panel1.npz")
    idx, y = d["idx_f"], d["y_f"]
    ok = idx >= 0
    miss_voltage = np.abs(references["voltage"][idx[ok]] - y[ok]).max()
    miss_published = np.abs(references["published"][idx[ok]] - y[ok]).max()
    assert miss_published < 1e-6
    assert miss_voltage == pytest.approx(0.12, abs=0.02)  # SPEC §3: "differs by 0.12"


def test_sampled_mode_does_not_match_fig2(nominal, shared_data):
    """The clean loop (voltage wiring, exact h', no clips, controller at 1 ms) is not what
    produced the figures."""
    params, _ = nominal
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    traj = simulate(params, sc, SimSettings(mode="sampled"))
    d = np.load(shared_data / "published_curves" / "fig2_panel1.npz")
    idx, y = d["idx_f"], d["y_f"]
    ok = idx >= 0
    miss = np.abs(np.asarray(traj["f"])[idx[ok]] - y[ok]).max()
    assert miss > 0.05, miss  # measured 0.127, against the paper mode's 3e-7


def test_voltage_wiring_setting_agrees_with_independent_loop(nominal, references):
    """``SimSettings(wiring="voltage")`` changes exactly the controller's "u" wire."""
    params, _ = nominal
    sc = Scenario.create(Squdel.create(), PaperDisturbance.create(1.0))
    traj = simulate(params, sc, SimSettings(wiring="voltage"))
    # same arithmetic as the "published" comparison above: rounding only
    f = np.asarray(traj["f"])
    np.testing.assert_allclose(
        references["voltage"], f, rtol=0, atol=rounding_atol(f, SimSettings())
    )
