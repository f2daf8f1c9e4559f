"""The packages' imports only go down the layers, and no module imports itself back through others.

Layers, top to bottom (DESIGN §2): ``cli`` -> ``demo`` -> ``eval`` -> ``experiment`` (which fits shapes
to images through the renderer) -> ``render`` -> ``data`` -> ``utils`` -> ``model``. A module may import its
own package and any lower layer. ``model`` imports no ``sdfrender``, drjit or mitsuba. Every import counts,
those inside functions too (read from the source, not from what happens to be loaded).
"""

from __future__ import annotations

import ast
from pathlib import Path

from tests.paths import REPO

RANK = {"utils": 0, "data": 1, "render": 2, "experiment": 3, "eval": 4, "demo": 5, "cli": 6, "__main__": 7}


def imports(path: Path) -> set[str]:
    """The dotted names a file imports (relative imports resolved; ``model/`` is ``sdfrender_model``)."""
    parts = path.relative_to(REPO).with_suffix("").parts
    module = ".".join(("sdfrender_model", *parts[1:]) if parts[0] == "model" else parts)
    return imports_in(path.read_text(), module)


def imports_in(source: str, module: str) -> set[str]:
    """The dotted names that ``source``, the text of ``module`` (``a.b.__init__`` for a package), imports,
    and those of the names it imports from them (a ``from`` import may name a module)."""
    package = module.removesuffix(".__init__") if module.endswith(".__init__") else module.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            found.add(base)
            found |= {f"{base}.{alias.name}" for alias in node.names}  # `from sdfrender.cli import doctor`
    return found


def layer(module: str) -> str:
    """``sdfrender.render.tracer`` -> ``render``; ``sdfrender.__init__`` -> ``utils`` (the version only)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in RANK else "utils"


def sdfrender_modules() -> dict[str, Path]:
    return {".".join(path.relative_to(REPO).with_suffix("").parts): path for path in (REPO / "sdfrender").rglob("*.py")}


def test_sdfrender_imports_only_go_down_the_layers():
    modules = sdfrender_modules()
    wrong = []
    for name, path in modules.items():
        own = layer(name)
        for target in imports(path):
            if not target.startswith("sdfrender.") or target.removesuffix(".__init__") not in {
                    module.removesuffix(".__init__") for module in modules}:
                continue
            other = layer(target)
            if other != own and (RANK[other] >= RANK[own]):
                wrong.append(f"{name} ({own}) imports {target} ({other})")
    assert not wrong, "\n".join(wrong)


def test_model_imports_no_sdfrender_drjit_or_mitsuba():
    wrong = [f"{path.name} imports {target}" for path in (REPO / "model").rglob("*.py") for target in imports(path)
             if target.split(".")[0] in ("sdfrender", "drjit", "mitsuba")]
    assert not wrong, wrong


def test_no_module_imports_itself_through_others():
    modules = {name.removesuffix(".__init__"): path for name, path in sdfrender_modules().items()}
    graph = {name: {target for target in imports(path) if target in modules and target != name}
             for name, path in modules.items()}
    for package in [name for name in modules if (modules[name].name == "__init__.py")]:
        graph[package] = {target for target in graph[package] if not target.startswith(package + ".")}
    visiting, done, cycles = set(), set(), []

    def visit(name: str, trail: list[str]) -> None:
        if name in visiting:
            cycles.append(" -> ".join(trail[trail.index(name):] + [name]))
            return
        if name in done:
            return
        visiting.add(name)
        for target in sorted(graph[name]):
            visit(target, trail + [name])
        visiting.discard(name)
        done.add(name)

    for name in sorted(graph):
        visit(name, [])
    assert not cycles, cycles


def test_the_checker_sees_imports_inside_functions_and_relative_ones():
    source = "def f():\n    from sdfrender.eval.report import report_page\n    from ..render import rigs\n"
    found = imports_in(source, "sdfrender.data.probe")
    assert {"sdfrender.eval.report", "sdfrender.render", "sdfrender.render.rigs"} <= found
    assert RANK[layer("sdfrender.eval.report")] > RANK[layer("sdfrender.data.probe")]


def test_model_is_imported_only_as_sdfrender_model():
    """The folder ``model/`` is the package ``sdfrender_model`` (pyproject.toml); an ``import model`` would
    find a user's own module of that name, or load a second copy of ours from a checkout."""
    sources = [*REPO.glob("sdfrender/**/*.py"), *REPO.glob("model/**/*.py"), *REPO.glob("tests/**/*.py"), *REPO.glob("bench/*.py")]
    wrong = [f"{path.relative_to(REPO)} imports {target}" for path in sources for target in imports(path)
             if target == "model" or target.startswith("model.")]
    assert not wrong, wrong
