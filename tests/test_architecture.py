"""Package boundaries (docs/architecture.md): the autopilot never imports the plant, the vehicle
library imports neither, and the plant never reads autopilot state except in the harness."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _imports(package: str) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for path in sorted((REPO / package).rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        names: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module.split(".")[0])
        out[str(path.relative_to(REPO))] = names
    return out


@pytest.mark.parametrize("package, forbidden", [
    ("autopilot", {"sitl", "gcs_tools"}),
    ("evtol", {"sitl", "autopilot", "gcs_tools"}),
])
def test_package_never_imports_the_forbidden_packages(package, forbidden):
    bad = {f: sorted(names & forbidden) for f, names in _imports(package).items() if names & forbidden}
    assert not bad, bad


def test_only_the_in_process_harness_and_its_clis_import_the_autopilot():
    users = {f for f, names in _imports("sitl").items() if "autopilot" in names}
    # sitl.fit flies candidates in process as sitl.run does (fit_model builds their airframe and preset).
    assert users <= {"sitl/harness.py", "sitl/run.py", "sitl/campaign.py", "sitl/fit.py", "sitl/fit_model.py"}, users


def test_the_plant_process_does_not_load_the_autopilot():
    import subprocess
    import sys

    code = "import sys, sitl.plant, sitl.metrics; print(any(m.startswith('autopilot') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.stdout.strip() == "False", out.stderr


def test_the_walker_sees_real_imports():
    # a guard against a test that cannot fail: the harness does import the autopilot
    assert "autopilot" in _imports("sitl")["sitl/harness.py"]
