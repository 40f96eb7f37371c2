"""The layering of docs/architecture.md: no module imports from a layer above its own.

Every import is read from the source (function-level imports included), so a lazy import that
climbs a layer fails here as surely as a top-level one.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "talkface"

# Lowest first. A module may import its own layer and any layer below it.
LAYERS: dict[str, int] = {
    "base": 0,  # errors, io, _random, audio, the package root and other cross-cutting helpers
    "corpus": 1,
    "features": 2,
    "dbn": 3,
    "synthesis": 4,
    "model": 5,
    "evaluation": 6,
    "app": 7,
}
TOP_LEVEL = {"model": "model", "cli": "app"}


def layer_of(module: str) -> str:
    """The layer of a dotted ``talkface.x.y`` module name."""
    parts = module.split(".")
    if len(parts) == 1:
        return "base"
    head = parts[1]
    if head in LAYERS and head not in ("base", "model"):
        return head
    return TOP_LEVEL.get(head, "base")


def module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, absolute module) for every talkface import in ``source``, relative ones resolved."""
    here = module.split(".")
    package = here if is_package else here[:-1]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.startswith("talkface")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("talkface"):
                found.append((node.lineno, target))
                # ``from talkface import model`` names a module in the import list
                if target == "talkface":
                    found += [(node.lineno, f"talkface.{a.name}") for a in node.names]
    return found


def upward_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    own = LAYERS[layer_of(module)]
    return [f"line {line}: {target} ({layer_of(target)})"
            for line, target in imports_of(source, module, is_package)
            if LAYERS[layer_of(target)] > own]


SOURCES = sorted(SRC.rglob("*.py"))


def test_layer_table_covers_every_package():
    packages = {p.name for p in SRC.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert packages <= set(LAYERS), packages - set(LAYERS)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(SRC)))
def test_no_upward_import(path: Path):
    module = module_name(path)
    upward = upward_imports(path.read_text(), module, path.name == "__init__.py")
    assert not upward, f"{module} ({layer_of(module)}) imports upward: {upward}"


def test_the_checker_sees_upward_imports():
    """The checker itself: lazy, relative and ``from talkface import`` forms are all caught."""
    source = ("def f():\n    from talkface.app.animate import animate_file\n"
              "    from ..model import x\n    from talkface import evaluation\n"
              "    from . import deform\n    from talkface.dbn import fit_dbn\n")
    found = upward_imports(source, "talkface.synthesis.probe")
    assert [f.split(": ")[1].split(" ")[0] for f in found] == [
        "talkface.app.animate", "talkface.model", "talkface.evaluation"]


def compiled_calls_across_modules(module) -> list[str]:
    """``caller -> callee`` for every compiled (numba) function of ``module`` whose code names a
    compiled function defined in another module (directly, or as ``other_module.name``).

    numba's on-disk cache checks only the source file of the function it caches: a compiled
    caller in one file keeps the machine code of a compiled callee of another file after that
    file is edited (a stale cache ran the old kernel in the E-step and hid a mutant).
    """
    import types

    from numba.core.registry import CPUDispatcher

    found = []
    for name, obj in vars(module).items():
        if not isinstance(obj, CPUDispatcher) or obj.py_func.__module__ != module.__name__:
            continue
        code, globs = obj.py_func.__code__, obj.py_func.__globals__
        names = set(code.co_names)
        for ref in names:
            target = globs.get(ref)
            candidates = []
            if isinstance(target, CPUDispatcher):
                candidates.append(target)
            elif isinstance(target, types.ModuleType) and target.__name__.startswith("talkface"):
                candidates += [getattr(target, attr) for attr in names
                               if isinstance(getattr(target, attr, None), CPUDispatcher)]
            found += [f"{name} -> {c.py_func.__module__}.{c.py_func.__name__}"
                      for c in candidates if c.py_func.__module__ != module.__name__]
    return sorted(set(found))


def _compiled_modules():
    import importlib

    mods = []
    for path in sorted(SRC.rglob("*.py")):
        source = path.read_text()
        if "njit" in source or "numba" in source:
            mods.append(module_name(path))
    return [importlib.import_module(m) for m in mods]


def test_no_compiled_function_calls_one_of_another_module():
    bad = [f"{m.__name__}: {c}" for m in _compiled_modules()
           for c in compiled_calls_across_modules(m)]
    assert not bad, "compiled calls across files (numba's cache would go stale): " + "; ".join(
        bad)


def test_the_checker_sees_compiled_calls_across_modules():
    import types

    from numba import njit

    from talkface.dbn import kernels

    fake = types.ModuleType("talkface_fake_module")
    namespace = {"__name__": fake.__name__, "kernels": kernels,
                 "all_finite": kernels.all_finite}
    exec("def caller(x):\n    return all_finite(x) and kernels.exp_nonpositive(x) is not None\n"
         "def alone(x):\n    return x + 1\n", namespace)
    fake.caller = njit(namespace["caller"])
    fake.alone = njit(namespace["alone"])
    assert compiled_calls_across_modules(fake) == [
        "caller -> talkface.dbn.kernels.all_finite",
        "caller -> talkface.dbn.kernels.exp_nonpositive"]
