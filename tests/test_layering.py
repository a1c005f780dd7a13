"""Import layering of the packages (docs/design/ARCHITECTURE.md, "Layers").

The packages form a stack; a module may import its own package and the packages below it,
never one above:

    passivity < rerun_sink < maze < learner < offline_data < actors < deploy < training < bench
    < services

Three further rules:

* ``passivity`` is the per-tick control math: NumPy and the standard library only.
* ``rerun_sink`` (where a Rerun recording goes) imports the standard library and Rerun only.
* ``learner`` is the learning code: no MuJoCo and no Ray, except in ``learner/actor.py`` (the
  Ray actor wrapper). Importing ``maze`` counts as importing MuJoCo (``maze`` imports it).

Every ``import`` and ``from ... import`` in every module is checked, including those inside
functions, methods and ``if TYPE_CHECKING:`` blocks; relative imports are resolved against
the module's package. The test reads source files only (``ast``), it imports nothing, and all
violations are reported together in one failure.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: The layers, lowest first. Imports point only down this list.
LAYERS = (
    "passivity",
    "rerun_sink",
    "maze",
    "learner",
    "offline_data",
    "actors",
    "deploy",
    "training",
    "bench",
    "services",
)
RANK = {name: i for i, name in enumerate(LAYERS)}

#: Third-party packages ``passivity`` may import besides the standard library.
PASSIVITY_ALLOWED = frozenset({"numpy", "__future__"})
#: Third-party packages ``rerun_sink`` may import besides the standard library (NumPy: Rerun
#: is built on it, so it adds nothing; the 3-D scene's arrays are NumPy's).
RERUN_SINK_ALLOWED = frozenset({"rerun", "numpy", "__future__"})
#: What ``learner`` may not import (outside ``LEARNER_RAY_MODULE``), with the reason.
LEARNER_FORBIDDEN = {
    "mujoco": "MuJoCo in the learning code",
    "maze": "maze imports MuJoCo",
    "ray": "Ray outside learner/actor.py",
}
#: The one learner module that may import Ray (the Ray actor wrapper).
LEARNER_RAY_MODULE = "learner/actor.py"

_STDLIB = frozenset(sys.stdlib_module_names) | {"__future__"}


def _module_files() -> list[Path]:
    files = []
    for package in LAYERS:
        pkg = ROOT / package
        if not pkg.is_dir():
            continue
        for path in sorted(pkg.rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            files.append(path)
    return files


def _package_parts(path: Path) -> list[str]:
    """Dotted package of the module at ``path`` (``a/b/c.py`` -> a.b; ``a/b/__init__.py`` ->
    a.b), as a list of names."""
    rel = path.relative_to(ROOT).with_suffix("")
    return list(rel.parts[:-1])


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute dotted name) of every import in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                base = node.module or ""
            else:
                pkg = _package_parts(path)
                up = node.level - 1
                if up > len(pkg):
                    found.append((node.lineno, "." * node.level + (node.module or "")))
                    continue
                parts = pkg[: len(pkg) - up] if up else pkg
                base = ".".join([*parts, *([node.module] if node.module else [])])
            if base:
                found.append((node.lineno, base))
            else:  # "from . import x" at the top of the tree: name the imported modules
                found.extend((node.lineno, alias.name) for alias in node.names)
    return sorted(found)


def _violations(path: Path) -> list[str]:
    rel = path.relative_to(ROOT).as_posix()
    own = rel.split("/", 1)[0]
    out = []
    for line, name in _imports(path):
        top = name.split(".", 1)[0]
        where = f"{rel}:{line}"
        if top == "" or name.startswith("."):
            out.append(f"{where}: import {name} (relative import above the top level)")
            continue
        if top in RANK and RANK[top] > RANK[own]:
            out.append(f"{where}: import {name} (upward: {own} is below {top})")
        # (A project package in passivity is already an upward import.)
        if (
            own == "passivity"
            and top not in RANK
            and top not in _STDLIB
            and top not in PASSIVITY_ALLOWED
        ):
            out.append(
                f"{where}: import {name} (passivity imports only NumPy and the standard library)"
            )
        if (
            own == "rerun_sink"
            and top not in RANK
            and top not in _STDLIB
            and top not in RERUN_SINK_ALLOWED
        ):
            out.append(
                f"{where}: import {name} (rerun_sink imports only Rerun, NumPy and the "
                "standard library)"
            )
        if own == "learner" and rel != LEARNER_RAY_MODULE and top in LEARNER_FORBIDDEN:
            out.append(f"{where}: import {name} ({LEARNER_FORBIDDEN[top]})")
    return out


def _installed_packages() -> list[str] | None:
    """``[tool.setuptools] packages`` of pyproject.toml (None where it cannot be read)."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        return None
    with open(ROOT / "pyproject.toml", "rb") as f:
        data = tomllib.load(f)
    packages = data.get("tool", {}).get("setuptools", {}).get("packages")
    return list(packages) if isinstance(packages, list) else None


def test_every_package_has_a_layer() -> None:
    """The packages the project installs are exactly the layers above, so that a new package
    cannot escape the layering by not being listed."""
    installed = _installed_packages()
    if installed is None:
        pytest.skip("pyproject.toml's package list is not readable here")
    unlisted = sorted(set(installed) - set(LAYERS))
    not_installed = sorted(set(LAYERS) - set(installed))
    assert not unlisted and not not_installed, (
        f"packages without a layer: {unlisted}; layers not installed: {not_installed}"
    )


def test_imports_follow_the_layers() -> None:
    files = _module_files()
    assert files, f"no modules found under {ROOT}"
    problems = [v for path in files for v in _violations(path)]
    if problems:
        pytest.fail(
            f"{len(problems)} import(s) break the layering ({' < '.join(LAYERS)}):\n  "
            + "\n  ".join(problems),
            pytrace=False,
        )


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (anywhere in its body). ``from a import b``
    names the module ``a.b`` where that is one, else ``a``; a package's ``__init__`` is the
    module ``a`` itself (importing ``a.b`` runs it first, which is no edge of its own: it is
    how Python imports, not something a module chose)."""
    files = _module_files()
    modules = {_module_name(p) for p in files}
    graph: dict[str, set[str]] = {}
    for path in files:
        me = _module_name(path)
        targets: set[str] = set()
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names if a.name in modules)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    pkg = me.split(".") if path.name == "__init__.py" else me.split(".")[:-1]
                    pkg = pkg[: len(pkg) - (node.level - 1)]
                    base = ".".join([*pkg, *([node.module] if node.module else [])])
                else:
                    base = node.module or ""
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    if sub in modules:
                        targets.add(sub)
                    elif base in modules:
                        targets.add(base)
        graph[me] = targets - {me}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]
    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_the_cycle_finder_finds_a_cycle() -> None:
    graph = {"a.x": {"a.y"}, "a.y": {"a.z"}, "a.z": {"a.x"}, "b": {"a.x"}, "c": set()}
    assert _cycles(graph) == [["a.x", "a.y", "a.z"]]


def test_no_module_imports_itself_through_a_cycle() -> None:
    """Between packages the layers forbid cycles; inside a package this does: two modules that
    import each other (even inside a function) are one job split in two, or a job that
    belongs below both. A package's ``__init__`` re-exporting its modules is no cycle unless
    one of them imports the package back."""
    cycles = _cycles(_import_graph())
    if cycles:
        pytest.fail(
            f"{len(cycles)} import cycle(s):\n  " + "\n  ".join(" <-> ".join(c) for c in cycles),
            pytrace=False,
        )
