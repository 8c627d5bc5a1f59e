"""The package's import structure (issue 13): layers, no cycles, lazy heavy libraries."""

import ast
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "torchvertex"
CORE = ("tissue", "geometry", "params", "patterning", "boundary", "energy", "dynamics", "topology", "stability",
        "hexagon", "halfedge", "extrusion", "outcomes", "rng", "errors")
UPPER = ("app", "config", "studies", "sweep", "stats", "render", "export", "trajectory", "runner", "results",
         "__main__")
FILES = ("trajectory", "export", "results")


def _module(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    name = ".".join(rel.parts)
    return name.removesuffix(".__init__")


def import_graph() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """Every import statement of the package (also inside functions): package modules and
    outside top-level packages each module imports."""
    mods = {_module(p): p for p in PKG.rglob("*.py")}
    inner, outer = defaultdict(set), defaultdict(set)
    for mod, path in mods.items():
        package = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(parts + ([base] if base else []))
                targets = [base] + [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in mods]
            else:
                continue
            for t in targets:
                if t.split(".")[0] != "torchvertex":
                    outer[mod].add(t.split(".")[0])
                    continue
                while t not in mods and "." in t:
                    t = t.rsplit(".", 1)[0]
                if t in mods and t not in (mod, "torchvertex"):
                    inner[mod].add(t)
    return inner, outer


def _layer(mod: str, names: tuple[str, ...]) -> bool:
    parts = mod.split(".")
    return len(parts) > 1 and parts[1] in names


def test_the_core_imports_nothing_above_it():
    inner, outer = import_graph()
    bad = [f"{m} -> {t}" for m in inner if _layer(m, CORE) for t in inner[m] if _layer(t, UPPER)]
    bad += [f"{m} -> {e}" for m in outer if _layer(m, CORE) for e in outer[m]
            if e in ("hydra", "omegaconf", "matplotlib", "h5py", "meshio")]
    assert not bad, bad


def test_files_do_not_step_and_studies_do_not_reach_into_the_app():
    inner, _ = import_graph()
    bad = [f"{m} -> {t}" for m in inner if _layer(m, FILES) for t in inner[m] if _layer(t, ("dynamics", "runner"))]
    bad += [f"{m} -> {t}" for m in inner if _layer(m, ("studies",)) for t in inner[m]
            if _layer(t, ("config", "app", "__main__"))]
    assert not bad, bad


def test_no_import_cycles():
    inner, _ = import_graph()
    seen: dict[str, int] = {}  # 1 on the stack, 2 done

    def visit(m: str, path: list[str]) -> None:
        seen[m] = 1
        for t in sorted(inner[m]):
            assert seen.get(t) != 1, "import cycle: " + " -> ".join([*path[path.index(t):], t]) if t in path else t
            if t not in seen:
                visit(t, [*path, t])
        seen[m] = 2

    for m in sorted(inner):
        if m not in seen:
            visit(m, [m])


def test_import_torchvertex_loads_no_heavy_library_and_keeps_the_backend():
    code = ("import sys; import torchvertex; "
            "print(sorted(m for m in ('matplotlib', 'h5py', 'meshio', 'scipy', 'hydra') if m in sys.modules)); "
            "import matplotlib, torchvertex.render, torchvertex.sweep, torchvertex.studies.appendage; "
            "print(matplotlib.get_backend())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"MPLBACKEND": "svg", "PATH": "/usr/bin:/bin"}).stdout.split("\n")
    assert out[0] == "[]"
    assert out[1] == "svg"
