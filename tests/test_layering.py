"""The package's layering rules (docs/architecture.md), checked on the source: which of its own packages
and modules each one may import, and which third-party engines it may touch."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "agbr_rerun"
BASE = {"errors", "config", "_version", "trial", "atomic", "npz", "threads"}

#: unit (a top-level module or subpackage) → the other units it may import
ALLOWED: dict[str, set[str]] = {
    "errors": set(),
    "config": set(),
    "_version": set(),
    "npz": set(),
    "atomic": set(),
    "threads": set(),
    "trial": {"errors"},
    "se2": {"errors"},
    "phase": {"errors"},
    "references": BASE | {"evaluate", "se2"},
    "markers": BASE,
    "mcap_chunks": {"threads", "atomic"},
    "mcap_io": BASE | {"mcap_chunks"},
    "readers": BASE | {"mcap_io"},
    "models": BASE,
    "evaluate": BASE | {"se2"},
    "kinematics": BASE | {"markers", "se2"},
    "pipeline": BASE | {"evaluate", "kinematics", "markers", "models", "phase", "se2"},
    "synth": BASE | {"readers", "se2", "markers"},
    "experiments": BASE
    | {
        "evaluate",
        "examples",
        "kinematics",
        "markers",
        "pipeline",
        "readers",
        "references",
        "se2",
        "synth",
        "models",
        "batch",
    },
    "report": BASE | {"evaluate", "experiments", "pipeline", "se2"},
    "rrd": BASE
    | {"annotation", "evaluate", "markers", "pipeline", "readers", "se2", "read_trial", "annotate", "load_model"},
    "annotation": BASE | {"batch", "evaluate", "pipeline", "readers", "rrd"},
    "convert": BASE | {"mcap_io", "readers", "batch"},
    "batch": BASE,
    "selection": BASE | {"evaluate", "experiments", "kinematics", "markers", "pipeline", "references", "se2"},
}
#: third-party engines and the only units that may import them
ENGINES = {
    "rerun": {"rrd", "annotation", "cli"},
    "matplotlib": {"report", "examples"},
    "dask": {"batch"},
    "distributed": {"batch"},
    "ezc3d": {"readers"},
}


def _imports(path: Path, parts: list[str]) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = parts[: len(parts) - node.level + (path.name == "__init__.py")]
                names = [node.module] if node.module else [a.name for a in node.names]
                out |= {".".join(base + [n]) for n in names}
            else:
                out.add(node.module)
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
    return out


def _units():
    for f in sorted(ROOT.rglob("*.py")):
        parts = list(f.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if len(parts) > 1:
            yield f, parts, parts[1]


@pytest.mark.parametrize("unit", sorted(ALLOWED))
def test_unit_imports_only_what_it_may(unit):
    bad = []
    for f, parts, u in _units():
        if u != unit:
            continue
        for target in _imports(f, parts):
            top = target.split(".")
            if top[0] == "agbr_rerun" and len(top) > 1 and top[1] != unit and top[1] not in ALLOWED[unit]:
                bad.append(f"{f.relative_to(ROOT.parent)} imports {target}")
            if top[0] in ENGINES and unit not in ENGINES[top[0]]:
                bad.append(f"{f.relative_to(ROOT.parent)} imports {target}")
    assert not bad, "\n".join(bad)


def test_every_unit_has_a_rule():
    units = {u for _, _, u in _units()} - {"cli", "demo", "examples"}  # the CLI and the demo only wire
    assert units <= set(ALLOWED), sorted(units - set(ALLOWED))


def test_the_report_never_imports_the_simulator_or_the_examples():
    for f, parts, u in _units():
        if u == "report":
            assert not {t for t in _imports(f, parts) if t.startswith(("agbr_rerun.synth", "agbr_rerun.examples"))}, f


def test_the_package_and_the_cli_start_without_the_heavy_libraries():
    """`import agbr_rerun` and `agbr --help` load none of Rerun, scikit-learn, SciPy's statistics or
    matplotlib; the public names are still the modules' own objects."""
    import subprocess
    import sys

    code = (
        "import sys, agbr_rerun, agbr_rerun.cli\n"
        "sys.argv = ['agbr', '--help']\n"
        "try:\n    agbr_rerun.cli.main()\nexcept SystemExit:\n    pass\n"
        "heavy = ('rerun', 'sklearn', 'scipy.stats', 'matplotlib', 'polars')\n"
        "print('HEAVY', [m for m in heavy if m in sys.modules])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT.parent, check=True)
    assert "HEAVY []" in out.stdout, out.stdout[-500:]

    import agbr_rerun
    from agbr_rerun import annotation, pipeline, readers

    assert agbr_rerun.annotate is annotation.annotate and agbr_rerun.load_model is pipeline.load_model
    assert agbr_rerun.read_trial is readers.read_trial
    eager = {"AgbrError", "MocapFormatError", "ModelError", "__version__"}
    assert set(agbr_rerun.__all__) == set(agbr_rerun._LAZY) | eager
    assert set(agbr_rerun.__all__) <= set(dir(agbr_rerun))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        agbr_rerun.nope  # noqa: B018
