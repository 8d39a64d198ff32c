"""The package's layering, enforced: every module imports only modules listed before it
in LAYERS (function-level imports included, so none can dodge a cycle), the library
never imports argparse, matplotlib, `plots`, `reports` or `cli`, no module outgrows its
one job, and benchmarks and experiments use only the public API."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "diffcapture"

# Bottom to top. A module may import any module above it in this list, never one below.
LAYERS = (
    "errors", "outputs", "pytree", "smallmath", "scenario", "scenario_io", "tune_options",
    "mjx_compat", "planar_tree", "mjcf", "jacobians", "planar", "measurement", "physics", "actuation", "contact",
    "control", "signals", "conditions", "envelope", "step", "stages", "rollout",
    "requirements", "cost", "evaluation",
    "gains_io", "grids", "chunk_store", "progress", "batch", "sweep", "objective", "tune",
    "search_box", "cmaes", "search", "descent", "nominal", "distributions", "dispersions", "montecarlo", "calibration", "calibration_analysis",
    "calibration_search",
    # host side: figures and files
    "plots", "plots.style", "plots.timeseries", "plots.actuators", "plots.scene",
    "plots.capture", "plots.maps", "plots.tuning", "plots.search", "plots.montecarlo",
    "plots.calibration",
    "reports", "reports.common", "reports.trajectory", "reports.sweeps", "reports.nominal",
    "reports.tuning", "reports.montecarlo", "reports.calibration",
    # the command line
    "cli.common", "cli.nominal", "cli.grid", "cli.range", "cli.tune", "cli.scenario",
    "cli.export_mjcf", "cli.montecarlo", "cli.calibrate", "cli", "cli.__main__",
)
LIBRARY = LAYERS[:LAYERS.index("plots")]
HOST_ONLY_IMPORTS = ("argparse", "matplotlib")
# Content that is data (the scenario's documented defaults) may be longer.
MAX_LINES = 400
LONG_ALLOWED = {"scenario"}


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def package_modules() -> dict[str, Path]:
    return {module_name(p): p for p in PACKAGE.rglob("*.py")}


def imported_modules(path: Path) -> set[str]:
    """Every module a file imports, anywhere in it, as written (absolute names)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text("utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import; use diffcapture.<module>"
            out.add(node.module)
            if node.module == "diffcapture":  # from diffcapture import X: X may be a module
                out.update(f"diffcapture.{a.name}" for a in node.names)
    return out


def internal(names: set[str], known: dict[str, Path]) -> set[str]:
    """The package's own modules among imported names (`diffcapture.a.b` -> `a.b`)."""
    out = set()
    for name in names:
        if name.startswith("diffcapture."):
            short = name[len("diffcapture."):]
            while short and short not in known:
                short = short.rpartition(".")[0]
            if short:
                out.add(short)
    return out


def test_every_module_has_a_layer():
    missing = sorted(set(package_modules()) - set(LAYERS) - {""})
    assert not missing, f"modules missing from LAYERS in {__file__}: {missing}"


@pytest.mark.parametrize("name", LAYERS)
def test_imports_point_down(name):
    known = package_modules()
    rank = {m: i for i, m in enumerate(LAYERS)}
    for dep in internal(imported_modules(known[name]), known):
        assert dep in rank, f"{name} imports {dep}, which has no layer"
        # importing a package's module first runs the package's __init__, which is
        # fine when that __init__ is a docstring (plots, reports) or the cli entry.
        if name.startswith(dep + "."):
            continue
        assert rank[dep] < rank[name], (
            f"diffcapture.{name} imports diffcapture.{dep}, which sits above it")


@pytest.mark.parametrize("name", LIBRARY)
def test_library_has_no_host_concerns(name):
    known = package_modules()
    names = imported_modules(known[name])
    for banned in HOST_ONLY_IMPORTS:
        assert not any(n == banned or n.startswith(banned + ".") for n in names), (
            f"library module diffcapture.{name} imports {banned}")
    host = [d for d in internal(names, known) if d.split(".")[0] in ("plots", "reports", "cli")]
    assert not host, f"library module diffcapture.{name} imports {host}"


def test_the_package_root_imports_nothing_eagerly():
    names = imported_modules(PACKAGE / "__init__.py")
    assert not [n for n in names if n.startswith("diffcapture")], names


@pytest.mark.parametrize("name", sorted(package_modules()))
def test_modules_stay_small(name):
    if name in LONG_ALLOWED:
        return
    n_lines = len(package_modules()[name].read_text("utf-8").splitlines())
    assert n_lines <= MAX_LINES, f"diffcapture.{name} has {n_lines} lines (> {MAX_LINES})"


@pytest.mark.parametrize("path", sorted([*ROOT.glob("benchmarks/*.py"),
                                         *ROOT.glob("experiments/*.py")]), ids=str)
def test_scripts_use_the_public_api(path):
    import diffcapture

    public = set(diffcapture.__all__)
    for node in ast.walk(ast.parse(path.read_text("utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and \
                node.module.startswith("diffcapture"):
            assert node.module == "diffcapture", (
                f"{path.name} imports from {node.module}: use `from diffcapture import ...`")
            bad = [a.name for a in node.names if a.name not in public]
            assert not bad, f"{path.name} imports {bad}, not in diffcapture.__all__"
        elif isinstance(node, ast.Import):
            bad = [a.name for a in node.names if a.name.startswith("diffcapture.")]
            assert not bad, f"{path.name} imports {bad}: use `from diffcapture import ...`"


def test_help_does_not_import_jax():
    """`diffcapture --help` must stay instant: the command line imports JAX only when a
    command runs."""
    code = ("import sys\nfrom diffcapture.cli import build_parser\nbuild_parser()\n"
            "heavy = [m for m in ('jax', 'mujoco', 'matplotlib') if m in sys.modules]\n"
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "", f"building the parser imported {out}"
