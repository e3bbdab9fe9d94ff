"""The package's modules import one another without a cycle, counting the imports made inside functions too: each
can be read (and loaded) after what it needs."""

from __future__ import annotations

import ast
import graphlib
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# package -> its folder (kernels/ and scenes/ install as warpgs.kernels and warpgs.scenes)
PACKAGES = {"warpgs": ROOT / "warpgs", "warpgs.kernels": ROOT / "kernels", "warpgs.scenes": ROOT / "scenes"}


def modules() -> dict[str, Path]:
    found = {}
    for package, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            parts = [p for p in path.relative_to(folder).with_suffix("").parts if p != "__init__"]
            found[".".join([package, *parts])] = path
    return found


def imported(name: str, path: Path, known) -> set[str]:
    """The package's modules that `name` imports anywhere in its file."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            targets = [base, *(f"{base}.{a.name}" for a in node.names)]
        else:
            continue
        out.update(t for t in targets if t in known and t != name)
    return out


def test_no_import_cycle():
    known = modules()
    graph = {name: imported(name, path, known) for name, path in known.items()}
    try:
        tuple(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as err:
        raise AssertionError(f"import cycle: {' -> '.join(err.args[1])}") from None


def test_every_subpackage_is_installed():
    """pyproject.toml lists the packages one by one (kernels/ and scenes/ install under other names), so a new
    subpackage of warpgs/ that is not listed would be left out of an installed copy."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {".".join(["warpgs", *init.parent.relative_to(ROOT / "warpgs").parts])
               for init in (ROOT / "warpgs").rglob("__init__.py")}
    assert folders | {"warpgs.kernels", "warpgs.scenes"} == listed


def test_kernel_modules_are_imported_under_one_alias():
    """Host code (the package, tests, tools, examples) imports a kernel module as `NAME as NAME_kernels` (see
    kernels/__init__.py), never its names one by one nor under another alias."""
    bad = []
    for folder in ("warpgs", "tests", "tools", "examples"):
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom):
                    module = node.module or ""
                    if module in ("kernels", "warpgs.kernels"):
                        bad += [f"{path.name}: {a.name} as {a.asname}" for a in node.names
                                if a.asname != f"{a.name}_kernels"]
                    elif module.startswith(("kernels.", "warpgs.kernels.")):
                        bad.append(f"{path.name}: from {module} import ...")
                elif isinstance(node, ast.Import):
                    bad += [f"{path.name}: import {a.name}" for a in node.names if a.name.startswith("warpgs.kernels.")]
    assert not bad, bad
