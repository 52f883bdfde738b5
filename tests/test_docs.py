"""The documentation cannot rot: the configuration reference is regenerated and compared, every
Python example of README.md and of docs/*.md is run (``make test-slow``),
the API page lists the public API, and the site builds with ``mkdocs build --strict`` (broken
links and anchors fail it).

Examples run in one subprocess (started from this file, ``--run-examples``), each file in a
fresh namespace, its blocks in order, with float64 switched off between files (each page must
set up what it uses, as a reader's fresh interpreter would). A block is skipped only when the
line before it says why: ``<!-- no-test: needs the shared data -->``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import time
import traceback

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
GENERATOR = ROOT / "tools" / "gen_config_reference.py"

#: Wall-clock limit of one file's examples [s]: a page's examples are meant to take seconds
#: (t_end of a second or less, a handful of iterations); this only stops a runaway.
FILE_TIMEOUT_S = 120
#: Limit of the whole examples subprocess [s] (every file at its own limit, plus start-up).
RUN_TIMEOUT_S = 600

_FENCE_OPEN = re.compile(r"^(?P<indent>\s*)```python\s*$")
_SKIP = re.compile(r"^\s*<!--\s*no-test:(?P<reason>.*?)-->\s*$")


@dataclasses.dataclass(frozen=True)
class Block:
    """One ```python block: its file, the line of its opening fence, its code, and the reason
    it is skipped (``None``: it runs)."""

    path: str
    line: int
    code: str
    skip: str | None


def python_blocks(path: pathlib.Path, root: pathlib.Path = ROOT) -> list[Block]:
    """The ```python blocks of a Markdown file, dedented by their fence's indent. A
    ``<!-- no-test: REASON -->`` line right before a fence (blank lines between allowed) skips
    that block; a marker without a reason is a ``ValueError``, as is an unclosed fence."""
    lines = path.read_text(encoding="utf-8").splitlines()
    rel = str(path.relative_to(root))
    blocks, i = [], 0
    while i < len(lines):
        m = _FENCE_OPEN.match(lines[i])
        if not m:
            i += 1
            continue
        indent, start = len(m.group("indent")), i
        j = start - 1
        while j >= 0 and not lines[j].strip():
            j -= 1
        skip = None
        marker = _SKIP.match(lines[j]) if j >= 0 else None
        if marker:
            skip = marker.group("reason").strip()
            if not skip:
                raise ValueError(f"{rel}:{j + 1}: a no-test marker must say why")
        body = []
        i += 1
        while i < len(lines) and lines[i].strip() != "```":
            text = lines[i]
            body.append(text[indent:] if not text[:indent].strip() else text.lstrip())
            i += 1
        if i == len(lines):
            raise ValueError(f"{rel}:{start + 1}: unclosed ```python block")
        blocks.append(Block(rel, start + 1, "\n".join(body) + "\n", skip))
        i += 1
    return blocks


def documentation_files() -> list[pathlib.Path]:
    """README.md and docs/*.md."""
    return [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]


def test_python_blocks_parser(tmp_path):
    """The parser finds indented blocks and skip markers, and refuses a marker without a
    reason (so that no block is skipped silently)."""
    page = tmp_path / "page.md"
    page.write_text(
        "text\n\n```python\nx = 1\n```\n\n- item\n\n  <!-- no-test: needs the shared data -->\n"
        "  ```python\n  y = 2\n\n  if y:\n      z = 3\n  ```\n\n```bash\nls\n```\n",
        encoding="utf-8",
    )
    blocks = python_blocks(page, tmp_path)
    assert [(b.line, b.code, b.skip) for b in blocks] == [
        (3, "x = 1\n", None),
        (10, "y = 2\n\nif y:\n    z = 3\n", "needs the shared data"),
    ]
    page.write_text("<!-- no-test: -->\n```python\nx = 1\n```\n", encoding="utf-8")
    with pytest.raises(ValueError, match="must say why"):
        python_blocks(page, tmp_path)


def _load_generator():
    spec = importlib.util.spec_from_file_location("gen_config_reference", GENERATOR)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_configuration_reference_is_current():
    """docs/configuration.md equals what tools/gen_config_reference.py makes of the code now:
    a key added, removed or given a new default in the code shows here until the page is
    regenerated (and the generator refuses a key it has no description of)."""
    expected = _load_generator().render()
    current = (DOCS / "configuration.md").read_text(encoding="utf-8")
    if current != expected:
        old, new = current.splitlines(), expected.splitlines()
        n = next((i for i, (a, b) in enumerate(zip(old, new, strict=False)) if a != b),
                 min(len(old), len(new)))  # fmt: skip
        pytest.fail(
            "docs/configuration.md is stale: run `.venv/bin/python tools/gen_config_reference.py`"
            f" (first difference at line {n + 1}:\n  file: {old[n] if n < len(old) else '<end>'}"
            f"\n  code: {new[n] if n < len(new) else '<end>'})"
        )


def test_api_page_lists_the_public_api():
    """docs/api.md has one ``::: piezojax.NAME`` entry per name of ``piezojax.__all__``, and
    no entry for a name that is not public."""
    import piezojax

    listed = re.findall(r"^::: piezojax\.(\w+)\s*$", (DOCS / "api.md").read_text(), re.M)
    public = set(piezojax.__all__)
    assert not public - set(listed), f"add to docs/api.md: {sorted(public - set(listed))}"
    assert not set(listed) - public, (
        f"not public, drop from docs/api.md: {sorted(set(listed) - public)}"
    )
    assert len(listed) == len(set(listed)), "a name is listed twice in docs/api.md"


@pytest.mark.slow  # a subprocess compiling every tour's programs (docs/testing.md)
@pytest.mark.parametrize("pages", ["README", "docs"])
def test_examples_run(pages, tmp_path):
    """Every ```python block of README.md (``README``) or of docs/*.md (``docs``) runs without
    an exception, each file's blocks in order in a fresh namespace (skips only where a marker
    gives the reason)."""
    files = []
    for path in documentation_files():
        if (path.name == "README.md") != (pages == "README"):
            continue
        blocks = [b for b in python_blocks(path) if b.skip is None]
        if blocks:
            files.append(dict(path=blocks[0].path,
                              blocks=[dict(line=b.line, code=b.code) for b in blocks]))  # fmt: skip
    assert files, "no Python examples found"
    job, report = tmp_path / "examples.json", tmp_path / "report.json"
    job.write_text(json.dumps(files), encoding="utf-8")
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.run(
        [sys.executable, __file__, "--run-examples", str(job), str(report), str(tmp_path / "cache")],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
    )  # fmt: skip
    if not report.exists():
        pytest.fail(f"the examples' process died (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
    results = json.loads(report.read_text(encoding="utf-8"))
    failed = [r for r in results if r["status"] != "ok"]
    summary = ", ".join(f"{r['path']} {r['seconds']:.1f} s" for r in results)
    assert not failed, (
        "examples failed:\n"
        + "\n".join(f"{r['path']}:{r['line']}: {r['status']}\n{r['error']}" for r in failed)
        + f"\n(times: {summary})"
    )


@pytest.mark.slow
def test_site_builds_strict(tmp_path):
    """``mkdocs build --strict`` passes: every page, link, anchor and API entry resolves."""
    for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python"):
        if importlib.util.find_spec(module.split(".")[0]) is None or (
            "." in module and importlib.util.find_spec(module) is None
        ):
            pytest.skip(f"{module} is not installed (pip install -e '.[docs]')")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT, env=dict(os.environ, NO_MKDOCS_2_WARNING="1"), capture_output=True, text=True,
        timeout=RUN_TIMEOUT_S,
    )  # fmt: skip
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stderr[-6000:]}"


# ------------------------------------------------------------------------------------------
# The examples' process


class _FileTimeout(Exception):
    pass


def _run_examples(job: pathlib.Path, report: pathlib.Path, cache: pathlib.Path) -> None:
    import warnings

    import jax

    # identical programs compiled by several pages (the README's tour repeats the pages'
    # examples) are compiled once: XLA's persistent cache, private to this run
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)

    def on_alarm(signum, frame):
        raise _FileTimeout(f"took longer than {FILE_TIMEOUT_S} s")

    signal.signal(signal.SIGALRM, on_alarm)
    results = []
    for f in json.loads(job.read_text(encoding="utf-8")):
        jax.config.update("jax_enable_x64", False)  # each page enables what it needs
        namespace = {"__name__": "__main__"}
        start, status, line, error = time.perf_counter(), "ok", None, ""
        signal.alarm(FILE_TIMEOUT_S)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("default")
                for b in f["blocks"]:
                    line = b["line"]
                    code = compile(b["code"], f"{f['path']}:{b['line']}", "exec")
                    exec(code, namespace)  # noqa: S102 - the documentation's own examples
        except _FileTimeout as err:
            status, error = "timeout", str(err)
        except BaseException:  # an example's failure of any kind is reported, not raised
            status, error = "failed", traceback.format_exc(limit=-6)
        finally:
            signal.alarm(0)
        results.append(dict(path=f["path"], line=line, status=status, error=error,
                            seconds=time.perf_counter() - start))  # fmt: skip
        print(f"{f['path']}: {status} in {results[-1]['seconds']:.1f} s", flush=True)
    report.write_text(json.dumps(results), encoding="utf-8")


if __name__ == "__main__" and len(sys.argv) == 5 and sys.argv[1] == "--run-examples":
    sys.path.insert(0, str(ROOT))
    _run_examples(*(pathlib.Path(a) for a in sys.argv[2:]))
