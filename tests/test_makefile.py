"""``make demo`` installs only what the demo needs and nothing when nothing changed; ``make test``
installs the dev and nuscenes extras. Checked with ``make -n`` (prints the commands, runs nothing)."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")


@pytest.fixture()
def project(tmp_path):
    """A copy of the Makefile and pyproject.toml beside a fake venv whose python exists."""
    for name in ("Makefile", "pyproject.toml"):
        shutil.copy(REPO / name, tmp_path / name)
    (tmp_path / ".venv" / "bin").mkdir(parents=True)
    (tmp_path / ".venv" / "bin" / "python").write_text("")
    return tmp_path


def dry_run(folder: Path, target: str) -> list[str]:
    # run as a top-level make even under `make test` (a sub-make inherits MAKEFLAGS / MAKELEVEL and prints
    # "Entering directory" lines)
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MAKELEVEL", "MFLAGS")}
    out = subprocess.run(["make", "-n", "--no-print-directory", target], cwd=folder, capture_output=True, text=True,
                         check=True, env=env).stdout
    return [line for line in out.splitlines() if line.strip()]


def test_make_demo_installs_only_the_demo_extra(project):
    lines = dry_run(project, "demo")
    installs = [line for line in lines if "pip install" in line]
    assert installs == [".venv/bin/pip install -q -e '.[sim]'"]
    assert lines[-1] == ".venv/bin/bfr demo"


def test_make_demo_skips_installing_when_nothing_changed(project):
    stamp = project / ".venv" / ".installed-demo"
    stamp.write_text("")
    later = (project / "pyproject.toml").stat().st_mtime + 10
    os.utime(stamp, (later, later))
    assert dry_run(project, "demo") == [".venv/bin/bfr demo"]
    # a changed pyproject.toml installs again
    os.utime(project / "pyproject.toml", (later + 10, later + 10))
    assert any("pip install" in line for line in dry_run(project, "demo"))


def test_make_test_installs_dev_and_nuscenes_extras(project):
    lines = dry_run(project, "test")
    assert ".venv/bin/pip install -q -e '.[dev,nuscenes]'" in lines
    assert ".venv/bin/pip install -q --no-deps nuscenes-devkit==1.2.0" in lines
    assert lines[-1] == ".venv/bin/python -m pytest -n 2"
