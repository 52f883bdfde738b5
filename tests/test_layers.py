"""The package's shape (docs/design.md): layers import one way, JAX internals only in ``_xla``, no
module over 500 lines, and no benchmark figures or dates in code comments or docstrings."""

import ast
import io
import pathlib
import re
import tokenize

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "piezojax"
MODULES = sorted(PACKAGE.rglob("*.py"))
MAX_LINES = 500

#: What each layer may import from piezojax (docs/design.md draws it). A layer always may import
#: itself; ``_pytree`` (the dataclass decorator) is open to every layer.
ALLOWED = {
    "models": set(),
    "sim": {"models", "gradients", "_xla", "limits"},
    "gradients": {"_xla"},
    "_xla": set(),
    "identify": {"models", "sim"},
    "studies": {"models", "sim", "gradients", "_xla", "limits"},
    "config": {"models", "sim", "gradients", "identify", "studies", "limits"},
    "plots": {"io"},
    "cli": {
        "models",
        "sim",
        "gradients",
        "_xla",
        "identify",
        "studies",
        "config",
        "plots",
        "io",
        "limits",
        "export",
        "_clock",
    },  # fmt: skip
    "io": set(),
    "limits": set(),
    "export": {"models", "sim", "_xla"},
    "_pytree": set(),
    "_clock": set(),
    "__init__": {"models", "sim", "gradients", "_xla", "identify", "studies", "config", "_clock"},
    "__main__": {"cli"},
}
#: Beyond their layer: the model comparison fits a list of fit configurations and saves its table
#: and figure.
EXTRA = {"identify/compare.py": {"config", "io", "plots"}}
#: Modules that state the equations (SPEC §1-5): no compiler or gradient machinery, whatever
#: their layer may otherwise import.
PHYSICS = ("models", "sim/loop.py", "sim/settings.py", "sim/integrate.py", "sim/metrics.py",
           "sim/digital.py")  # fmt: skip
INTERNALS = re.compile(r"\bjax\.(interpreters|extend|_src|core)\b|from jax import (core|_src)")


def layer(path: pathlib.Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def piezojax_imports(path: pathlib.Path) -> set[str]:
    """The first component below ``piezojax`` of every import of the module (``piezojax`` itself
    for ``from piezojax import __version__``)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        for n in names:
            parts = n.split(".")
            if parts[0] != "piezojax" or len(parts) < 2:
                continue
            if (PACKAGE / parts[1]).is_dir() or (PACKAGE / f"{parts[1]}.py").is_file():
                found.add(parts[1])
    return found


def ids(paths):
    return [str(p.relative_to(PACKAGE)) for p in paths]


@pytest.mark.parametrize("path", MODULES, ids=ids(MODULES))
def test_imports_run_one_way(path):
    own, rel = layer(path), str(path.relative_to(PACKAGE))
    bad = piezojax_imports(path) - ALLOWED[own] - EXTRA.get(rel, set()) - {own, "_pytree"}
    assert not bad, f"{rel} ({own}) imports {sorted(bad)}"
    if rel.startswith(PHYSICS):
        machinery = piezojax_imports(path) & {"_xla", "gradients"}
        assert not machinery, f"{rel} states the physics but imports {sorted(machinery)}"


@pytest.mark.parametrize("path", MODULES, ids=ids(MODULES))
def test_jax_internals_only_in_xla(path):
    if layer(path) == "_xla":
        return
    hits = [n for n, line in enumerate(path.read_text().splitlines(), 1) if INTERNALS.search(line)]
    assert not hits, f"{path.relative_to(PACKAGE)}: JAX internals on lines {hits}"


@pytest.mark.parametrize("path", MODULES, ids=ids(MODULES))
def test_no_module_over_the_limit(path):
    n = len(path.read_text().splitlines())
    assert n <= MAX_LINES, f"{path.relative_to(PACKAGE)} has {n} lines > {MAX_LINES}"


#: What a benchmark log looks like in prose: a date, "measured with/in/on", a speed-up ("1.6x
#: cheaper", "3-4x faster"), a timing at a batch size or against another ("7 ms instead of").
#: (Messages printed to users are not prose here: only comments and docstrings.)
FIGURES = re.compile(
    r"\b20\d\d-\d\d-\d\d\b|\b(Measured|measured) (with|in|on)\b|"
    r"\b\d+(\.\d+)?(-\d+(\.\d+)?)? ?x (faster|slower|cheaper|dearer)\b|"
    r"\b\d+(\.\d+)? ?(ms|µs|us|s) (instead|per call|at batch)\b"
)


def prose(path: pathlib.Path) -> list[tuple[int, str]]:
    """The comments and docstrings of a module, line by line, with their line numbers."""
    text = path.read_text()
    out = [(tok.start[0], tok.string) for tok in tokenize.generate_tokens(io.StringIO(text).readline)
           if tok.type == tokenize.COMMENT]  # fmt: skip
    for node in ast.walk(ast.parse(text)):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr):
            doc = body[0].value
            if isinstance(doc, ast.Constant) and isinstance(doc.value, str):
                out += [(doc.lineno + i, s) for i, s in enumerate(doc.value.splitlines())]
    return out


@pytest.mark.parametrize("path", MODULES, ids=ids(MODULES))
def test_no_benchmark_figures_in_comments(path):
    hits = [f"{n}: {s.strip()}" for n, s in prose(path) if FIGURES.search(s)]
    assert not hits, f"{path.relative_to(PACKAGE)} carries figures: " + " | ".join(hits)


def test_the_checks_can_fail():
    assert FIGURES.search("the kernel is 3-4x faster at batch 1")
    assert FIGURES.search("Measured with benchmarks/bench_simulate.py")
    assert not FIGURES.search("the measured force f (erratum 5), a 50 ms smoothing window")
    assert INTERNALS.search("from jax.interpreters import ad")
