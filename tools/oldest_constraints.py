"""Print a pip constraints file that pins every dependency in pyproject.toml to its lower bound.

``make test-oldest`` installs the package with these pins into ``.venv-oldest`` and runs the
suite there, so that each ``>=`` bound in pyproject.toml is a version the suite has passed with.
Covered: ``project.dependencies``, every ``project.optional-dependencies`` extra and
``build-system.requires``. A project or extra dependency without a ``>=`` bound is an error (its
oldest version would be whatever pip picks); a build requirement without one (``wheel``) is left
to pip.

Usage: ``python tools/oldest_constraints.py [pyproject.toml] > constraints.txt``
"""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

_REQ = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)\s*(\[[^\]]*\])?\s*(.*?)\s*(;.*)?$")


def lower_bound(requirement: str) -> tuple[str, str | None]:
    """``(name, version)`` of ``requirement``'s ``>=`` clause (``None`` where it has none)."""
    m = _REQ.match(requirement)
    if m is None:
        raise ValueError(f"cannot parse requirement {requirement!r}")
    name, spec = m.group(1), m.group(3)
    bounds = [c.strip()[2:].strip() for c in spec.split(",") if c.strip().startswith(">=")]
    if len(bounds) > 1:
        raise ValueError(f"{requirement!r} has more than one '>=' clause")
    return name, bounds[0] if bounds else None


def constraints(pyproject: Path) -> list[str]:
    data = tomllib.loads(pyproject.read_text(encoding="utf-8"))
    project = data["project"]
    required = list(project.get("dependencies", []))
    for extra in project.get("optional-dependencies", {}).values():
        required += extra
    lines, missing = [], []
    for req in required:
        name, version = lower_bound(req)
        if version is None:
            missing.append(req)
        else:
            lines.append(f"{name}=={version}")
    if missing:
        raise SystemExit(f"{pyproject}: no '>=' lower bound on {', '.join(missing)}")
    for req in data.get("build-system", {}).get("requires", []):
        name, version = lower_bound(req)
        if version is not None:
            lines.append(f"{name}=={version}")
    return lines


if __name__ == "__main__":
    path = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parents[1] / "pyproject.toml"
    print("\n".join(constraints(path)))
