"""The jaxpr -> C99 emitter (piezojax.export, issue 21 §3): the generated C, compiled with the
system's compiler under the strict flags and loaded with ctypes, against the JAX function.

Tolerance: |C - JAX| <= U * eps * S(x) elementwise, the first-order bound of
``piezojax.export.rounding``: every operation's result may differ by U = 16 ulp between libm and
XLA (elementary functions differ by up to 7 ulp in float64, 4 in float32; XLA's fused
multiply-adds skip one rounding), and S(x) = sum_k |t_k dy/dt_k| is the condition number of the
output with respect to its intermediate results t_k, computed exactly by differentiating the
jaxpr with each result perturbed. S = 0 demands identical results (sign(0)). The boundary inputs
sit exactly on the selects' thresholds (|s| = L, |e| = l, sign(0)), where both sides compare
exactly computed values or the function is continuous.
"""

import dataclasses
import functools
import re
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from piezojax.export import (
    ExportError,
    count_flops,
    emit_function,
    emit_statements,
    rounding,
    supported_primitives,
)
from piezojax.export import compiler as cc
from piezojax.export._c import CTypes
from piezojax.models import controllers, nonsmooth, params

EXTRA_FLAGS = ("-Wshadow", "-Wdouble-promotion", "-Wfloat-conversion", "-Wundef")

needs_cc = pytest.mark.skipif(cc.find_cc() is None, reason="no C compiler (cc) on PATH")


# --- the functions under test (together every supported primitive that matters) ----------


def elementwise(x, y):
    """Arithmetic, comparisons, boolean logic, selects, casts: one vector of results."""
    c = lambda v: jnp.asarray(v, x.dtype)  # noqa: E731
    ax, ay = jnp.abs(x) + 0.1, jnp.abs(y) + 0.5
    i = (x > 0).astype(jnp.int32) + (y > 0).astype(jnp.int32)
    b = ((x < y) & ~(x >= 0.5)) | ((x == y) ^ (x != 0.25)) | (x <= -1.0)
    return jnp.stack([
        x + y, x - y, x * y, x / ay, -x, jnp.maximum(x, y), jnp.minimum(x, y), jnp.abs(x),
        jnp.sign(x), jnp.exp(x / 4), jnp.log(ay), jnp.tanh(x), jnp.sqrt(ax), jax.lax.rsqrt(ay),
        ax**y, x**3, ax**-2, x**0, jnp.square(y), jax.nn.sigmoid(x), jax.lax.clamp(c(-1.0), x, c(2.0)),
        jnp.clip(y, -0.5, 0.75), jnp.where(b, x, y), jax.lax.select_n(i, x, y, x * y),
        (3 * x).astype(jnp.int32).astype(x.dtype), (x > y).astype(x.dtype),
        jnp.where(x.astype(bool), 1.0, 2.0), jnp.floor(x), jnp.round(y), jax.lax.rem(x, c(0.75)),
        jnp.expm1(x / 8) + jnp.log1p(ax) + jnp.sin(x) * jnp.cos(y) + jnp.arctan2(x, ay),
    ])  # fmt: skip


def rk4_substeps(x, v, w, k):
    """Ten RK4 substeps of a damped, tanh-stiffened oscillator: a scan over a three-scalar
    carry, with outer values (w and the (3,) gain vector k, statically indexed) as constants."""
    k0, k1, k2 = k[0], k[1], k[2]

    def field(s):
        x, v, e = s
        return v, -w * w * x - k0 * v - k1 * jnp.tanh(k2 * x), v * v

    def step(s, _):
        dt = 0.01
        a = field(s)
        b = field(jax.tree.map(lambda q, d: q + 0.5 * dt * d, s, a))
        c = field(jax.tree.map(lambda q, d: q + 0.5 * dt * d, s, b))
        d = field(jax.tree.map(lambda q, d: q + dt * d, s, c))
        return jax.tree.map(lambda q, *r: q + dt / 6 * (r[0] + 2 * r[1] + 2 * r[2] + r[3]),
                            s, a, b, c, d), None  # fmt: skip

    (x, v, e), _ = jax.lax.scan(step, (x, v, 0.0 * x), None, length=10)
    return x, v, e


def counted_loop(x, y):
    """``fori_loop`` with static bounds (a scan with a counter carry) that reads the counter."""
    return jax.lax.fori_loop(0, 6, lambda i, c: c * 0.5 + y * i + jnp.tanh(c), x)


def scan_xs(c, xs):
    """A scan over an input array, forward and reversed, with stacked outputs."""
    step = lambda c, a: (c * 0.5 + jnp.exp(-a * a), c - a)  # noqa: E731
    c1, ys = jax.lax.scan(step, c, xs)
    c2, zs = jax.lax.scan(step, c1, xs * 2, reverse=True)
    return c2, ys, zs


@jax.custom_jvp
def soft_abs(x):
    return jnp.sqrt(x * x + 1e-6)


soft_abs.defjvp(lambda p, t: (soft_abs(p[0]), t[0] * p[0] / soft_abs(p[0])))


@jax.custom_vjp
def scaled_sin(x):
    return 2 * jnp.sin(x)


scaled_sin.defvjp(lambda x: (scaled_sin(x), x), lambda x, g: (2 * jnp.cos(x) * g,))


def calls(x, y):
    """pjit, custom_jvp, custom_vjp and checkpoint: each inlined."""
    inner = jax.jit(lambda a, b: a * jnp.exp(-b * b))
    return inner(x, y) + soft_abs(x - y) + scaled_sin(y) + jax.checkpoint(lambda a: a * a)(x)


def arrays(k, x):
    """Small static arrays: slices, reshape, broadcast, concatenate, stack, split, flip, iota,
    dot, reductions, a dynamic_slice at a constant index, a transpose."""
    m = jnp.stack([k, k * x]).T  # (3, 2)
    r = jnp.concatenate([k[1:], jnp.full((2,), x)])  # (4,)
    a, b = jnp.split(r, [1])
    d = jax.lax.dynamic_slice(k, (1,), (2,))
    total = jnp.dot(k, jnp.arange(3, dtype=k.dtype)) + m.reshape(-1).sum() + jnp.max(k) * jnp.min(b)
    return jnp.concatenate([total[None], jnp.flip(d) * a, m[:, 1] - jnp.prod(d), m.sum(axis=0)])


def dynamic_loops(x, n):
    """A while loop with a run-time trip count and a cond."""
    y = jax.lax.fori_loop(0, n, lambda i, c: c * 0.5 + 1.0, x)
    return jax.lax.cond(y > 1.5, lambda a: a * 2.0, lambda a: -a, y)


def saturation(s, L, M):
    return nonsmooth.saturation(s, L, M)


def barrier_ratio(e, l):
    return nonsmooth.barrier_ratio(e, l)


def smooth_sign(s, eps):
    return nonsmooth.sign(s, eps)


def law(g, c, e, f, u, h, h_rate, delta, f_ref_rate, int_e):
    v, _ = controllers.control_law(g, c, e=e, f=f, u=u, h=h, h_rate=h_rate, delta=delta,
                                   f_ref_rate=f_ref_rate, int_e=int_e)  # fmt: skip
    return v


@dataclasses.dataclass(frozen=True)
class Pair:
    a: jax.Array
    b: jax.Array


jax.tree_util.register_dataclass(Pair, data_fields=["a", "b"], meta_fields=[])


def swap_step(p, s, y):
    """A state updated in place: its fields swap (the writes must not clobber the reads)."""
    v = p["gain"] * (s.a - y)
    return Pair(a=s.b, b=s.a + v), v


def stacked(rows):
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *rows)


def check_close(got, want, S, eps, what):
    got, want = np.concatenate([np.ravel(g) for g in jax.tree.leaves(got)]), np.asarray(want)
    tol = rounding.ULPS * eps * S
    bad = ~(np.abs(got.astype(np.float64) - want) <= tol)
    assert not bad.any(), (
        f"{what}: C {got[bad]} vs JAX {want[bad]}, |diff| {np.abs(got - want)[bad]} > tol {tol[bad]}"
    )


# --- the compiled cases -------------------------------------------------------------------

P = params.force_coefficients(params.parameter_set(1))
KINDS = ("blf", "pi_ff", "smc_ff")
GAINS = {k: controllers.ControllerGains.create(k) for k in KINDS}
GAINS["smc_smooth"] = controllers.ControllerGains.create("smc_ff", sign_eps=0.3)


def cases(dtype):
    """name -> (fn, example args, arg names, out names, returns)."""
    z = jnp.zeros((), dtype)
    k = jnp.array([0.4, 2.0, 1.5], dtype)
    cast = lambda t: jax.tree.map(lambda a: jnp.asarray(a, dtype), t)  # noqa: E731
    out = {
        "elementwise": (elementwise, (z, z), ("x", "y"), ("out",), None),
        "rk4": (rk4_substeps, (z, z, z, k), ("x", "v", "w", "k"), ("x1", "v1", "e1"), None),
        "counted": (counted_loop, (z, z), ("x", "y"), ("r",), "r"),
        "scan_xs": (scan_xs, (z, jnp.zeros(4, dtype)), ("c", "xs"), ("c2", "ys", "zs"), None),
        "calls": (calls, (z, z), ("x", "y"), ("r",), "r"),
        "arrays": (arrays, (k, z), ("k", "x"), ("out",), None),
        "loops": (dynamic_loops, (z, jnp.int32(0)), ("x", "n"), ("r",), "r"),
        "saturation": (saturation, (z, z, z), ("s", "L", "M"), ("r",), "r"),
        "barrier": (barrier_ratio, (z, z), ("e", "l"), ("r",), "r"),
        "sign": (smooth_sign, (z, z), ("s", "eps"), ("r",), "r"),
        "unused": (lambda x, y: 2 * x, (z, z), ("x", "y"), ("r",), "r"),
        "swap": (swap_step, ({"gain": z}, Pair(z, z), z), ("p", "s", "y"), ("s", "v"), "v"),
    }
    for kind, g in GAINS.items():
        args = (cast(g), cast(P), *[z] * 8)
        names = ("g", "c", "e", "f", "u", "h", "h_rate", "delta", "f_ref_rate", "int_e")
        out[f"law_{kind}"] = (law, args, names, ("v",), "v")
    return out


@functools.cache
def built(real: str):
    """Every case emitted at ``real`` precision into one translation unit."""
    dtype = jnp.float64 if real == "double" else jnp.float32
    fns = {
        name: emit_function(
            fn, args, name=f"case_{name}", arg_names=an, out_names=on, returns=r, real=real
        )  # fmt: skip
        for name, (fn, args, an, on, r) in cases(dtype).items()
    }
    typedefs = "".join(f.typedefs for f in fns.values())
    source = "#include <math.h>\n\n" + typedefs + "\n".join(f.definition for f in fns.values())
    return fns, source


@pytest.fixture(scope="module")
def libs(tmp_path_factory):
    if cc.find_cc() is None:
        pytest.skip("no C compiler (cc) on PATH")
    out = {}
    for real in ("double", "float"):
        fns, source = built(real)
        d = tmp_path_factory.mktemp(real)
        lib = cc.compile_shared(source, d, name=real, flags=cc.STRICT_FLAGS + EXTRA_FLAGS)
        out[real] = {name: cc.bind(lib, f) for name, f in fns.items()}
    return out


def samples(name, rng, n=64):
    """Random inputs for case ``name``, plus the boundary points of its selects."""
    u = lambda lo, hi, size=n: rng.uniform(lo, hi, size)  # noqa: E731
    table = lambda *cols: list(zip(*cols, strict=True))  # noqa: E731
    if name == "elementwise":
        x, y = u(-3, 3), u(-3, 3)
        x[:6], y[:6] = [0.0, 0.25, 0.5, -1.0, 1.0, 2.0], [0.0, 0.25, 0.5, 0.0, 1.0, -0.5]
        return table(x, y)
    if name == "rk4":
        return table(u(-2, 2), u(-2, 2), u(0.5, 3), [np.array(k) for k in u(0.1, 3, (n, 3))])
    if name in ("counted", "calls", "unused"):
        return table(u(-3, 3), u(-3, 3))
    if name == "scan_xs":
        return table(u(-2, 2), u(-2, 2, (n, 4)))
    if name == "arrays":
        return table(u(-2, 2, (n, 3)), u(-2, 2))
    if name == "loops":
        return table(u(-3, 3), rng.integers(-1, 8, n).astype(np.int32))
    if name == "saturation":
        L, s = u(0.5, 10), u(-30, 30)
        s[:4] = [L[0], -L[1], 0.0, L[3] * (1 + 1e-15)]
        return table(s, L, L + u(0.05, 5))
    if name == "barrier":
        l, e = u(0.1, 2), u(-1.9, 1.9)
        e[:3] = [0.0, l[1] * (1 - 1e-9), -l[2] * (1 + 1e-9)]  # |e| = l: test_barrier_singular
        return table(e, l)
    if name == "sign":
        s, eps = u(-2, 2), np.where(rng.random(n) < 0.5, 0.0, u(0.01, 1))
        s[:3], eps[:3] = 0.0, [0.0, 0.5, 0.0]
        return table(s, eps)
    if name == "swap":
        return [
            ({"gain": g}, Pair(a, b), y)
            for g, a, b, y in table(u(0, 2), u(-2, 2), u(-2, 2), u(-2, 2))
        ]
    g = GAINS[name.removeprefix("law_")]
    e = u(-0.6, 0.6)
    e[:4] = [0.0, g.l * (1 - 1e-6), -g.l * (1 - 1e-6), 0.5 * g.l]  # near the barrier, on the axis
    cols = [e, u(-50, 50), u(-50, 50), u(-20, 20), u(-200, 200), u(-20, 20), u(-100, 100), u(-1, 1)]
    cols[7][:1] = 0.0  # with e = 0: the sliding-mode sign at exactly 0
    return [(g, P, *row) for row in table(*cols)]


NAMES = list(cases(jnp.float64))


@functools.cache
def _sensitivity(name, fn, treedef, avals):
    example = jax.tree.unflatten(treedef, [jnp.zeros(s, d) for s, d in avals])
    return rounding.sensitivity(fn, example)


def sensitivity(name, fn, example):
    """``rounding.sensitivity``, compiled once per case (the float test reuses the double's)."""
    leaves, treedef = jax.tree.flatten(example)
    return _sensitivity(name, fn, treedef, tuple((a.shape, a.dtype) for a in leaves))


def compare(lib, fn, rows, eps, what, dtype):
    """Every row of arguments through the C and the jitted JAX function, within the bound."""
    cast = lambda t: jax.tree.map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(  # noqa: E731
        jnp.asarray(a).dtype, jnp.floating) else jnp.asarray(a), t)  # fmt: skip
    rows = [cast(r) for r in rows]
    wide = [jax.tree.map(lambda a: jnp.asarray(a, jnp.float64) if a.dtype == dtype else a, r)
            for r in rows]  # fmt: skip
    S = np.asarray(sensitivity(what, fn, wide[0])(stacked(wide)))
    f = jax.jit(fn)
    for k, args in enumerate(rows):
        want = np.concatenate([np.ravel(o) for o in jax.tree.leaves(f(*args))])
        check_close(lib(*args), want.astype(np.float64), S[k], eps, f"{what} row {k}")


@needs_cc
@pytest.mark.parametrize("name", NAMES)
def test_double_matches_jax(libs, name):
    fn = cases(jnp.float64)[name][0]
    rows = samples(name, np.random.default_rng(NAMES.index(name)))
    compare(libs["double"][name], fn, rows, 2.0**-52, name, jnp.float64)


@needs_cc
@pytest.mark.parametrize("name", ["elementwise", "rk4", "calls", "saturation", "law_blf",
                                  "law_smc_ff", "swap"])  # fmt: skip
def test_float_matches_jax_float32(libs, name):
    fn = cases(jnp.float32)[name][0]
    rows = samples(name, np.random.default_rng(100 + NAMES.index(name)))
    compare(libs["float"][name], fn, rows, 2.0**-23, name, jnp.float32)


@needs_cc
def test_barrier_singular(libs):
    """Exactly on the barrier (|e| = l) the gap l*l - e*e is 0 in C but, through XLA's fused
    multiply-add, the rounding error of l*l, of either sign; the floor then takes that sign. So
    only the magnitude e / floor is defined there, and it agrees."""
    f = jax.jit(barrier_ratio)
    for l in np.random.default_rng(3).uniform(0.1, 2, 16):
        for e in (l, -l):
            c, j = libs["double"]["barrier"](e, l), float(f(e, l))
            assert np.isfinite(c) and abs(float(c)) == abs(j), (e, l, c, j)


# --- the C itself ---------------------------------------------------------------------------


@needs_cc
@pytest.mark.parametrize("real", ["double", "float"])
def test_generated_file_compiles_cleanly(tmp_path, real):
    """A generated file under exactly the flags of issue 21, and with no warning at all."""
    fns, source = built(real)
    path = tmp_path / "generated.c"
    path.write_text(source)
    flags = [*cc.STRICT_FLAGS, *EXTRA_FLAGS, "-c", "-o", str(tmp_path / "g.o"), str(path)]
    r = subprocess.run([cc.find_cc(), *flags], capture_output=True, text=True)
    assert r.returncode == 0 and not r.stderr, r.stderr


@pytest.mark.parametrize("real", ["double", "float"])
def test_source_is_dependency_free(real):
    fns, source = built(real)
    assert re.findall(r"#include.*", source) == ["#include <math.h>"]
    for word in ("static", "malloc", "free", "goto", "extern"):
        assert not re.search(rf"\b{word}\b", source), word
    for name, f in fns.items():  # no call of itself (no recursion), and (void) for the unused
        assert f.definition.count(f"{f.name}(") == 1, name
    assert "(void)y;" in fns["unused"].definition and "(void)x;" not in fns["unused"].definition


def test_float_build_does_no_double_arithmetic():
    """No double type, double function or unsuffixed floating literal in the float source
    (and the build passes -Wdouble-promotion -Wfloat-conversion in the fixture)."""
    fns, source = built("float")
    assert not re.search(r"\bdouble\b", source)
    double_fns = r"\b(tanh|exp|log|sqrt|fabs|pow|fmax|fmin|fmod|sin|cos|atan2|floor|rint)\("
    assert not re.search(double_fns, source)
    literals = re.findall(r"(?<![\w.])\d+\.\d*(?:e[+-]?\d+)?f?|(?<![\w.])\d+e[+-]?\d+f?", source)
    assert literals and all(x.endswith("f") for x in literals), [
        x for x in literals if x[-1] != "f"
    ]


def test_literals_round_trip():
    rng = np.random.default_rng(0)
    xs = np.concatenate([rng.standard_normal(200) * 10.0 ** rng.integers(-30, 30, 200),
                         [0.0, -0.0, 1.0, 0.1, np.pi, 1e-300, 1.7e308, 2.0**-1074]])  # fmt: skip
    d, f = CTypes("double"), CTypes("float")
    for x in xs:
        assert float(d.literal(x, np.float64).strip("()")) == x
        if abs(x) < 3e38:
            assert np.float32(f.literal(x, np.float32).strip("()").rstrip("f")) == np.float32(x)
    assert f.literal(1.7e308, np.float64) == "HUGE_VALF"  # a double beyond float's range
    assert (
        d.literal(np.inf, np.float64) == "HUGE_VAL"
        and f.literal(-np.inf, np.float32) == "(-HUGE_VALF)"
    )
    assert d.literal(-3, np.int32) == "(-3)" and d.literal(2**40, np.int64) == "1099511627776LL"


def test_emit_statements_binds_any_expressions():
    """The lower level: inputs read from struct fields, outputs written back in place after
    every read, one scalar returned last."""
    closed = jax.make_jaxpr(lambda a, b, y: (b, a + y, a * b))(1.0, 2.0, 3.0)
    body = emit_statements(closed, ["s->a", "s->b", "y"], ["s->a", "s->b", None])
    lines = body.text.splitlines()
    assert lines[-1].strip().startswith("return ") and body.used == (True, True, True)
    writes = [i for i, line in enumerate(lines) if line.strip().startswith("s->")]
    reads = [i for i, line in enumerate(lines) if "= s->" in line or "* s->" in line]
    assert writes and max(reads) < min(writes)


# --- what the emitter refuses, and the flop count -----------------------------------------


def test_unsupported_primitive_is_named():
    with pytest.raises(ExportError, match=r"primitive 'cumsum' is not supported by the C "
                                          r"emitter \(supported: .*tanh"):  # fmt: skip
        emit_function(lambda k: jnp.cumsum(k), (jnp.zeros(3),), name="f", arg_names=("k",),
                      out_names=("r",))  # fmt: skip


def test_run_time_index_is_refused():
    with pytest.raises(ExportError, match="dynamic_slice' with a run-time index"):
        emit_function(lambda k, i: k[i], (jnp.zeros(3), 1), name="f", arg_names=("k", "i"),
                      out_names=("r",))  # fmt: skip


def test_bad_arguments():
    f = lambda x: (x, 2 * x)  # noqa: E731
    kw = dict(name="f", arg_names=("x",), out_names=("a", "b"))
    with pytest.raises(ValueError, match="real must be one of"):
        emit_function(f, (1.0,), real="half", **kw)
    with pytest.raises(ValueError, match="only a pytree argument can be updated in place"):
        emit_function(f, (1.0,), name="f", arg_names=("x",), out_names=("x", "b"))
    with pytest.raises(ValueError, match="emitter's"):
        emit_statements(jax.make_jaxpr(lambda x: x)(1.0), ["t1"], ["y"])
    with pytest.raises(ExportError, match="not a valid C identifier"):
        emit_function(f, (1.0,), name="f", arg_names=("int",), out_names=("a", "b"))
    with pytest.raises(ValueError, match="must name a scalar output"):
        emit_function(lambda x: x * jnp.ones(2), (1.0,), name="f", arg_names=("x",),
                      out_names=("a",), returns="a")  # fmt: skip


def test_flops_counted_from_the_jaxpr():
    j = lambda f, *a: count_flops(jax.make_jaxpr(f)(*a))  # noqa: E731
    x, k = 0.5, jnp.ones(3)
    assert j(lambda x, y: x * y + jnp.tanh(x), x, x) == 3
    assert j(lambda x: x**3, x) == 2 and j(lambda x: x**-3, x) == 3 and j(lambda x: x**4, x) == 2
    assert j(lambda x, y: jnp.where(x > y, jnp.abs(x), jnp.maximum(x, -y)), x, x) == 0
    scan = lambda x: jax.lax.scan(lambda c, _: (c * 0.5 + 1.0, None), x, None, length=5)[0]  # noqa: E731
    assert j(scan, x) == 10
    assert j(lambda k: jnp.dot(k, k), k) == 5 and j(lambda k: k.sum(), k) == 2
    assert j(lambda x: jax.lax.cond(x > 0, lambda a: a * 2, lambda a: a + 1, x), x) == 2
    assert j(lambda x: jax.jit(lambda a: a / 3)(x), x) == 1
    with pytest.raises(ExportError, match="while loop"):
        j(dynamic_loops, x, 3)


def test_realistic_cases_use_supported_primitives():
    fns, _ = built("double")
    met = set().union(*(f.primitives for f in fns.values()))
    assert {"tanh", "select_n", "sign", "abs", "div", "jit", "scan", "custom_jvp_call",
            "custom_vjp_call", "integer_pow", "while", "cond"} <= met  # fmt: skip
    assert met <= set(supported_primitives())
    assert fns["law_blf"].flops == count_flops(
        jax.make_jaxpr(law)(*cases(jnp.float64)["law_blf"][1])
    )
