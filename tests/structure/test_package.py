"""What importing sotif does to the interpreter: a version from the metadata, and no global
matplotlib backend switched by a library module."""

import ast
import importlib.metadata
import subprocess
import sys
from pathlib import Path

import sotif

ROOT = Path(sotif.__file__).parent
REPO = ROOT.parent


def test_version_is_the_installed_metadata():
    assert sotif.__version__ == importlib.metadata.version("sotif")


def test_version_without_metadata_says_unknown():
    code = ("import importlib.metadata as m\n"
            "def missing(name): raise m.PackageNotFoundError(name)\n"
            "m.version = missing\n"
            "import sotif; print(sotif.__version__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert out.stdout.strip() == "0+unknown"


def test_no_module_selects_a_backend_or_uses_pyplot():
    offenders = []
    for path in sorted(ROOT.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [f"{node.module}.{a.name}" for a in node.names] if isinstance(node, ast.ImportFrom)
                     else [])
            if any(n.startswith("matplotlib.pyplot") for n in names):
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno} imports pyplot")
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "use"
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "matplotlib"):
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno} calls matplotlib.use")
    assert not offenders, "\n".join(offenders)


def test_figures_are_made_under_the_users_backend_without_changing_it(tmp_path):
    code = (
        "import matplotlib; matplotlib.use('svg')\n"
        "import sotif.evaluation.report as er, sotif.runtime.report, sotif.scenario.plots\n"
        "from pathlib import Path\n"
        "curve = [{'threshold': 1.0, 'ACR': 0.5, 'FAR': 0.2}]\n"
        f"path = er.plot_acr_far(curve, {{}}, Path({str(tmp_path)!r}) / 'c.png')\n"
        "print(matplotlib.get_backend(), path.read_bytes()[:8] == b'\\x89PNG\\r\\n\\x1a\\n')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert out.stdout.split() == ["svg", "True"]
