"""Configurations: the nominal file loads to SPEC's numbers; every kind of bad input is refused
with a ``ConfigError`` that names the key; soft conditions warn instead."""

import copy
import math
import pathlib
import tomllib
import warnings

import jax
import numpy as np
import pytest

from piezojax.config.common import ConfigError
from piezojax.config.simulation import load_config, parse_config
from piezojax.gradients.strategy import Reverse
from piezojax.models.observer import observer_gain
from piezojax.models.params import PHYSICAL_NAMES, TABLE_I, force_coefficients

PAPER = pathlib.Path(__file__).resolve().parents[1] / "configs" / "paper.toml"


@pytest.fixture(scope="module")
def paper_raw() -> dict:
    return tomllib.loads(PAPER.read_text())


@pytest.fixture
def raw(paper_raw) -> dict:
    """A fresh, mutable copy of configs/paper.toml's mapping."""
    return copy.deepcopy(paper_raw)


def refused(raw: dict, *needles: str) -> str:
    """Assert that ``raw`` is refused with a message containing every needle; return it."""
    with pytest.raises(ConfigError) as info:
        parse_config(raw)
    msg = str(info.value)
    for needle in needles:
        assert needle in msg, f"{needle!r} not in {msg!r}"
    assert "\n" not in msg
    return msg


def no_warnings(raw: dict):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return parse_config(raw)


# --------------------------------------------------------------------------------------------
# The nominal file


def test_paper_config_is_the_nominal_run():
    cfg = load_config(PAPER)
    p = cfg.params
    assert cfg.dtype == "float64" and p.plant.A.dtype == np.float64
    assert p.plant.as_dict() == pytest.approx(TABLE_I[1], rel=0, abs=0)  # read, no arithmetic
    c = force_coefficients(p.plant)
    # SPEC §1 prints a1..a5 of set 1 to 6 decimals: agreement to half a unit of the last digit.
    expected = dict(a1=1.035957, a2=0.828055, a3=0.221524, a4=0.768640, a5=0.205629)
    for name, value in expected.items():
        assert float(getattr(c, name)) == pytest.approx(value, abs=5e-7), name
    # K3 = 200 -> k_o = 66.594510 and K = (26.4, 22.776471, 200) (SPEC §2, printed to 6 decimals)
    assert float(p.observer.theta) == 8.8 and float(p.observer.l_o) == 10.2
    assert float(p.observer.k_o) == pytest.approx(66.594510, abs=5e-7)
    K = np.asarray(observer_gain(p.observer))
    np.testing.assert_allclose(K, [26.4, 22.776471, 200.0], atol=5e-7)
    g = p.controller
    assert (g.kind, g.feedback) == ("blf", "measured")
    got = {n: float(getattr(g, n)) for n in ("l", "k1", "k2", "L1", "M1", "L2", "M2")}
    assert got == dict(l=0.65, k1=120.0, k2=100.0, L1=7.0, M1=7.1, L2=15.0, M2=16.0)
    s = cfg.settings
    assert (s.t_end, s.dt, s.mode, s.method, s.n_steps) == (10.0, 1e-3, "paper", "dopri5", 10000)
    sc = cfg.scenario
    assert (float(sc.f0), float(sc.h0), float(sc.f_hat0), float(sc.h_hat0)) == (1.5, 2.0, 0, 0)
    assert float(sc.reference.value(0.0)) == pytest.approx(2.0, abs=1e-15)  # f^d(0) = 2
    assert float(sc.disturbance.gain) == 1.0
    assert p.model is p.plant  # no [model]: observer and controller assume the plant


def test_paper_config_loads_without_warnings(raw):
    no_warnings(raw)


def test_model_section_overrides_only_the_named_parameter(raw):
    raw["model"] = {"B": 0.3}
    p = parse_config(raw).params
    assert float(p.model.B) == 0.3 and float(p.plant.B) == 0.40648
    for n in PHYSICAL_NAMES:
        if n != "B":
            assert float(getattr(p.model, n)) == float(getattr(p.plant, n)), n
    assert float(force_coefficients(p.model).a1) == float(force_coefficients(p.plant).a1)


def test_model_section_can_name_another_set(raw):
    raw["model"] = {"set": 4}
    p = parse_config(raw).params
    assert float(p.model.A) == TABLE_I[4]["A"] and float(p.plant.A) == TABLE_I[1]["A"]


def test_plant_by_physical_keys_and_set_overrides(raw):
    raw["plant"] = dict(TABLE_I[1])
    got = parse_config(raw).params.plant.as_dict()
    assert got == pytest.approx(TABLE_I[1], rel=0, abs=0)  # read, no arithmetic
    raw["plant"] = {"set": 1, "A": 0.5}
    P = parse_config(raw).params.plant
    assert float(P.A) == 0.5 and float(P.B) == TABLE_I[1]["B"]


def test_real_files_in_tmp_path(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text(PAPER.read_text().replace("t_end = 10.0", "t_end = 2.0"))
    assert load_config(good).settings.t_end == 2.0
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER.read_text().replace("k1 = 120.0", "k1 = -1.0"))
    with pytest.raises(ConfigError, match=r"controller\.k1"):
        load_config(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("[plant\nset = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(broken)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


# --------------------------------------------------------------------------------------------
# Structure: sections and keys


def test_unknown_section(raw):
    raw["controler"] = {"k1": 1.0}
    refused(raw, "controler")


def test_section_that_is_not_a_table(raw):
    raw["plant"] = 1
    refused(raw, "plant")


@pytest.mark.parametrize(
    "section",
    ["plant", "model", "observer", "controller", "reference", "disturbance", "initial",
     "simulation"],
)  # fmt: skip
def test_unknown_key_in_each_section(raw, section):
    raw.setdefault(section, {})["bogus_key"] = 1.0
    refused(raw, f"{section}.bogus_key")


@pytest.mark.parametrize("section", ["plant", "reference", "disturbance"])
def test_missing_required_section(raw, section):
    del raw[section]
    refused(raw, f"[{section}]")


@pytest.mark.parametrize("section", ["reference", "disturbance"])
def test_missing_signal_kind(raw, section):
    del raw[section]["kind"]
    refused(raw, f"{section}.kind")


def test_unknown_signal_kind(raw):
    raw["reference"]["kind"] = "triangle"
    refused(raw, "reference.kind", "triangle")


@pytest.mark.parametrize(
    "section, table, key",
    [
        ("reference", {"kind": "squdel", "omega": 1.0}, "reference.kappa"),
        ("reference", {"kind": "step", "time": 1.0, "initial": 0.0}, "reference.final"),
        ("reference", {"kind": "sines", "amplitudes": [1.0]}, "reference.omegas"),
        ("disturbance", {"kind": "paper"}, "disturbance.gain"),
        ("disturbance", {"kind": "constant"}, "disturbance.level"),
    ],
)
def test_missing_kind_specific_key(raw, section, table, key):
    raw[section] = table
    refused(raw, key)


def test_key_of_another_signal_kind(raw):
    raw["disturbance"] = {"kind": "constant", "level": 1.0, "gain": 2.0}
    refused(raw, "disturbance.gain")


def test_plant_missing_physical_key_without_set(raw):
    raw["plant"] = {n: v for n, v in TABLE_I[1].items() if n != "k_ob"}
    refused(raw, "plant.k_ob")


@pytest.mark.parametrize("value", [5, 0, "1", True, 1.5])
def test_plant_set_out_of_range(raw, value):
    raw["plant"] = {"set": value}
    refused(raw, "plant.set")


def test_plant_source_unknown_and_without_set(raw):
    raw["plant"] = {"set": 2, "source": "paper"}
    refused(raw, "plant.source")
    raw["plant"] = dict(TABLE_I[1], source="file")
    refused(raw, "plant.source", "plant.set")


@pytest.mark.parametrize(
    "key, value", [("alpha2", 0.0), ("d_p", -1.0), ("k_ob", 0.0), ("A", -0.1), ("B", -0.1)]
)
def test_plant_outside_physical_domain(raw, key, value):
    raw["plant"][key] = value
    refused(raw, f"plant.{key}")


# --------------------------------------------------------------------------------------------
# Values


@pytest.mark.parametrize(
    "section, key, value",
    [
        ("controller", "k1", -1.0),
        ("controller", "k2", -100.0),
        ("controller", "l", 0.0),
        ("controller", "L1", 0.0),
        ("simulation", "dt", 0.0),
        ("simulation", "dt", -1e-3),
        ("simulation", "t_end", 0.0),
        ("simulation", "t_end", -10.0),
        ("simulation", "clip", 0.0),
        ("observer", "theta", 0.0),
        ("observer", "l_o", -10.2),
        ("observer", "K3", 0.0),
    ],
)
def test_nonpositive_values(raw, section, key, value):
    raw[section][key] = value
    refused(raw, key)


@pytest.mark.parametrize(("L", "M"), [("L1", "M1"), ("L2", "M2")])
def test_saturation_bound_not_above_corner(raw, L, M):
    raw["controller"][M] = raw["controller"][L]
    refused(raw, M, L)


@pytest.mark.parametrize(
    "section, key, value",
    [
        ("controller", "k1", "120"),
        ("controller", "l", True),
        ("observer", "theta", [8.8]),
        ("plant", "A", "0.4"),
        ("reference", "omega", "fast"),
        ("disturbance", "gain", math.nan),
        ("initial", "f", "1.5"),
        ("simulation", "dt", "1e-3"),
        ("simulation", "t_end", math.inf),
    ],
)
def test_non_numeric_values(raw, section, key, value):
    raw[section][key] = value
    refused(raw, f"{section}.{key}")


def test_non_numeric_list_entry(raw):
    raw["reference"] = {"kind": "sines", "amplitudes": [1.0, "x"], "omegas": [1.0, 2.0]}
    refused(raw, "reference.amplitudes")


@pytest.mark.parametrize(
    "key, value",
    [("mode", "simulink"), ("mode", 1), ("method", "ode45"), ("method", ["rk4"]),
     ("dtype", "float16"), ("dtype", 64)],
)  # fmt: skip
def test_unknown_simulation_choices(raw, key, value):
    raw["simulation"][key] = value
    refused(raw, f"simulation.{key}")


@pytest.mark.parametrize("key, value", [("kind", "lqr"), ("feedback", "observer")])
def test_unknown_controller_choices(raw, key, value):
    raw["controller"][key] = value
    refused(raw, f"controller.{key}")


def test_boolean_settings_must_be_booleans(raw):
    raw["simulation"]["checkpoint"] = "yes"
    refused(raw, "simulation.checkpoint")
    raw["simulation"]["checkpoint"] = False
    raw["simulation"]["remat_step"] = 1
    refused(raw, "simulation.remat_step")
    raw["simulation"]["remat_step"] = False
    for key in ("forward_sensitivity_max", "forward_sensitivity_width"):
        for bad in (-1, 2.0, True):
            raw["simulation"][key] = bad
            refused(raw, f"simulation.{key}")
        raw["simulation"][key] = 0
    # both limits 0 and remat_step = false: the reverse pass without rematerialisation
    assert parse_config(raw).gradient == Reverse(remat=False)
    raw["initial"]["allow_outside_barrier"] = "yes"
    refused(raw, "initial.allow_outside_barrier")


def test_Ts_must_be_a_multiple_of_dt(raw):
    raw["simulation"].update(mode="sampled", Ts=2.5e-3)
    refused(raw, "simulation.Ts", "multiple")
    raw["simulation"]["Ts"] = 2e-3
    assert parse_config(raw).settings.substeps == 2


def test_Ts_in_paper_mode(raw):
    raw["simulation"]["Ts"] = 2e-3
    refused(raw, "simulation.Ts")


def test_t_end_must_be_a_multiple_of_the_step(raw):
    raw["simulation"]["t_end"] = 1.0005
    refused(raw, "simulation.t_end")


def test_k_o_and_K3_together(raw):
    raw["observer"]["k_o"] = 66.0
    refused(raw, "observer.k_o", "observer.K3")


# --------------------------------------------------------------------------------------------
# Observer feasibility (SPEC §2, §5): error if not Hurwitz, warning if only S > 0 fails

K_O = 66.594510


def test_observer_not_hurwitz_is_an_error(raw):
    # theta = 1 <= cbrt(k_o l_o)/2 = 4.39: Lambda - K C has eigenvalues with positive real part
    raw["observer"] = {"theta": 1.0, "l_o": 10.2, "k_o": K_O}
    refused(raw, "observer", "Hurwitz", "theta")


def test_S_not_positive_definite_is_a_warning(raw):
    # l_o = 10.3 > theta^3/k_o = 10.233 (S not > 0), but theta = 8.8 > cbrt(k_o l_o)/2 = 4.40
    raw["observer"] = {"theta": 8.8, "l_o": 10.3, "k_o": K_O}
    with pytest.warns(UserWarning, match="S is not positive definite"):
        cfg = parse_config(raw)
    assert float(cfg.params.observer.l_o) == 10.3


def test_S_positive_definite_just_inside_the_edge(raw):
    raw["observer"] = {"theta": 8.8, "l_o": 10.2, "k_o": K_O}
    no_warnings(raw)


@pytest.mark.parametrize("section", ["plant", "model"])
def test_B_not_above_Gamma_is_a_warning(raw, section):
    raw[section] = {"set": 2, "source": "file"}  # B = Gamma = 0.0084 (SPEC §1)
    with pytest.warns(UserWarning, match=rf"{section}: B = .*Gamma"):
        cfg = parse_config(raw)
    assert float(getattr(cfg.params, section).B) == 0.0084


def test_table_set_2_has_B_above_Gamma(raw):
    raw["plant"] = {"set": 2}
    no_warnings(raw)


# --------------------------------------------------------------------------------------------
# The barrier's initial condition (Assumption 4)


@pytest.mark.parametrize("f0", [2.66, 1.34, 3.0, 0.0])
def test_initial_error_outside_barrier_is_an_error(raw, f0):
    raw["initial"]["f"] = f0  # f^d(0) = 2, l = 0.65: |e(0)| >= l
    refused(raw, "e(0)", "allow_outside_barrier")


def test_initial_error_outside_barrier_allowed(raw):
    raw["initial"].update(f=3.0, allow_outside_barrier=True)
    assert float(parse_config(raw).scenario.f0) == 3.0


def test_estimate_feedback_reads_the_observer_initial_state(raw):
    # The letter's (36) as printed: e(0) = f_hat(0) - f^d(0) = -2, outside the barrier.
    raw["controller"]["feedback"] = "estimate"
    refused(raw, "e(0)")
    raw["initial"]["f_hat"] = 1.8
    assert parse_config(raw).params.controller.feedback == "estimate"


def test_baselines_do_not_need_the_barrier(raw):
    raw["controller"] = {"kind": "pi_ff"}
    raw["initial"]["f"] = 3.0
    assert parse_config(raw).params.controller.kind == "pi_ff"


# --------------------------------------------------------------------------------------------
# dtype


def test_float32_config(raw):
    raw["simulation"]["dtype"] = "float32"
    cfg = parse_config(raw)
    assert cfg.dtype == "float32"
    assert cfg.params.plant.A.dtype == np.float32 and cfg.scenario.f0.dtype == np.float32


def test_float64_config_while_x64_disabled(raw, x64_disabled):
    assert not jax.config.jax_enable_x64
    refused(raw, "simulation.dtype", "jax_enable_x64")
    raw["simulation"]["dtype"] = "float32"
    assert parse_config(raw).params.plant.A.dtype == np.float32


def test_x64_restored_after_toggle():
    assert jax.config.jax_enable_x64  # the fixture above put it back (conftest enables it)


@pytest.mark.parametrize("value", [-1.0, 0.0])
def test_gain_domain_is_worded_like_every_other_number(raw, value):
    # l <= 0 is one condition, one message (not ">= 0" for -1 and "> 0" for 0)
    raw["controller"]["l"] = value
    assert refused(raw) == f"'controller.l' must be > 0, got {value!r}"
    raw["controller"]["l"] = 0.65
    raw["controller"]["k1"] = value - 1.0
    assert refused(raw) == f"'controller.k1' must be >= 0, got {value - 1.0!r}"
