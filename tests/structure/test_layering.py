"""The package reads like the paper from the bottom up, and no import runs back up.

Every ``sotif`` import in every module — top-level or lazy inside a function — must go to the
module's own package or to a lower layer. A lazy import may keep a heavy dependency off the import
path of a command that does not need it; it may not hide a cycle.
"""

import ast
from pathlib import Path

import sotif

ROOT = Path(sotif.__file__).parent

# Lowest first. Packages on one line are peers: they may not import each other.
LAYERS = [
    {"errors"},
    {"timing", "cache", "interrupts"},
    {"parallel"},
    {"quantify"},
    {"data", "outputs"},
    {"synth", "perception", "planning"},
    {"evaluation", "scenario", "sil"},
    {"runtime"},
    {"training"},
    {"config"},
    {"benchmarks"},
    {"cli"},
    {"__main__"},
]
RANK = {name: rank for rank, names in enumerate(LAYERS) for name in names}


def top_package(module: str) -> str:
    return module.split(".")[1] if module.count(".") else "__init__"


def sotif_imports(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] if node.module != "sotif" else [f"sotif.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        for name in names:
            if name.startswith("sotif.") or name == "sotif":
                yield node.lineno, name


def test_every_package_has_a_layer():
    packages = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    modules = {p.stem for p in ROOT.glob("*.py") if p.stem != "__init__"}
    assert packages | modules <= set(RANK), sorted((packages | modules) - set(RANK))


def test_no_import_runs_back_up():
    upward = []
    for path in sorted(ROOT.rglob("*.py")):
        module = ".".join(path.relative_to(ROOT.parent).with_suffix("").parts)
        own = top_package(module)
        if own == "__init__":
            continue   # the package root re-exports the perception core
        for line, name in sotif_imports(path):
            target = name.split(".")[1] if "." in name else "__init__"
            if target == own:
                continue
            if target == "__init__" or RANK[target] >= RANK[own]:
                upward.append(f"{path.relative_to(ROOT.parent)}:{line} imports {name}")
    assert not upward, "\n".join(upward)


def test_the_package_root_imports_only_the_quantification_core():
    targets = {name.split(".")[1] for _, name in sotif_imports(ROOT / "__init__.py")}
    assert targets <= {"errors", "quantify"}, targets
