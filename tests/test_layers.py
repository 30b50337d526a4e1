"""The layer rule (docs/architecture.md), enforced by import-linter's contracts in pyproject.toml:
every import goes down, and the roles of one layer do not import each other."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("coordination", "fleetlink", "mavlinkio", "records", "agent", "ground_station", "sim", "world", "pacekeeper")
LINT = ("import sys; from importlinter.cli import lint_imports; "
        "sys.exit(lint_imports(config_filename='pyproject.toml', no_cache=True, no_logo=True))")


def lint(root: Path) -> subprocess.CompletedProcess:
    # cwd first on sys.path: the packages of ``root`` win over the editable install's finder
    return subprocess.run([sys.executable, "-c", LINT], cwd=root, capture_output=True, text=True, timeout=120)


def test_the_project_keeps_its_layers():
    res = lint(ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 broken" in res.stdout


@pytest.mark.parametrize("module, planted, importer", [
    ("agent/vehicle_client.py", "import world.vehicle", "agent.vehicle_client -> world.vehicle"),  # the companion computer
    ("ground_station/station.py", "import agent.process", "ground_station.station -> agent.process"),  # siblings
    ("coordination/law.py", "import fleetlink.wire", "coordination.law -> fleetlink.wire"),  # the core is pure
    ("sim/simulator.py", "import pacekeeper.report.plots", "sim.simulator -> pacekeeper.report.plots"),
    ("pacekeeper/report/merge.py", "import pacekeeper.deploy.launcher", "pacekeeper.report.merge -> pacekeeper.deploy.launcher"),
])
def test_a_wrong_way_import_breaks_a_contract(tmp_path, module, planted, importer):
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{planted}  # planted by the test\n")
    res = lint(tmp_path)
    assert res.returncode != 0
    assert "BROKEN" in res.stdout and importer in res.stdout, res.stdout
