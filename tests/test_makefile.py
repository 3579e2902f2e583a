"""``make demo`` and ``make test`` install exactly the lock file, and nothing when nothing changed; the lock
check names every drifted package. The Makefile is checked with ``make -n`` (prints the commands, runs nothing)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "requirements"))
import check as lock_check  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")

INSTALL = [".venv/bin/python -m pip install -q --no-deps -r requirements/lock.txt",
           ".venv/bin/python -m pip install -q --no-deps --no-build-isolation -e ."]
CHECK = ".venv/bin/python requirements/check.py requirements/lock.txt"
LINT = ".venv/bin/python -m ruff check src tests benchmarks examples"


@pytest.fixture()
def project(tmp_path):
    """A copy of the Makefile, pyproject.toml and the lock beside a fake venv whose python exists."""
    for name in ("Makefile", "pyproject.toml", "requirements/lock.txt"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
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


def test_make_demo_and_make_test_install_the_lock_then_check_it(project):
    for target, run in (("demo", [".venv/bin/bfr demo"]), ("test", [LINT, ".venv/bin/python -m pytest -n 2"])):
        lines = dry_run(project, target)
        assert [line for line in lines if "pip install" in line] == INSTALL
        assert lines[-1 - len(run):] == [CHECK, *run]


def test_nothing_is_installed_when_nothing_changed(project):
    stamp = project / ".venv" / ".installed"
    stamp.write_text("")
    later = max((project / n).stat().st_mtime for n in ("pyproject.toml", "requirements/lock.txt")) + 10
    os.utime(stamp, (later, later))
    assert dry_run(project, "demo") == [CHECK, ".venv/bin/bfr demo"]
    # a changed lock installs again
    os.utime(project / "requirements/lock.txt", (later + 10, later + 10))
    assert [line for line in dry_run(project, "demo") if "pip install" in line] == INSTALL


def test_the_lock_pins_every_package_exactly():
    pins = lock_check.read_lock(REPO / "requirements" / "lock.txt")
    assert {"torch", "numpy", "embreex", "pillow", "scipy", "nuscenes-devkit", "pytest", "pip", "setuptools",
            "ruff"} <= set(pins)
    assert pins["torch"].startswith("2.13.0")
    text = (REPO / "requirements" / "lock.txt").read_text()
    assert all("==" in line for line in text.splitlines() if line.strip() and not line.startswith("#"))


def test_drift_names_each_package():
    lock = {"numpy": "2.4.6", "torch": "2.13.0+cpu", "tqdm": "4.70.2"}
    have = {"numpy": "2.4.5", "torch": "2.13.0+cpu", "six": "1.16.0", "bfr": "0.1.0"}
    assert lock_check.drift(lock, have) == ["numpy: locked 2.4.6, installed 2.4.5",
                                            "tqdm: locked 4.70.2, not installed",
                                            "six: installed 1.16.0, not in the lock"]
    assert lock_check.normalize("typing_extensions") == lock_check.normalize("Typing.Extensions") == "typing-extensions"


def test_the_check_fails_on_a_drifted_lock_and_names_the_line(tmp_path):
    lock = tmp_path / "lock.txt"
    lock.write_text("# comment\nnumpy==0.0.1\n")
    done = subprocess.run([sys.executable, str(REPO / "requirements" / "check.py"), str(lock)],
                          capture_output=True, text=True)
    assert done.returncode == 1 and f"{lock}: numpy: locked 0.0.1, installed " in done.stderr
    lock.write_text("numpy>=2\n")
    done = subprocess.run([sys.executable, str(REPO / "requirements" / "check.py"), str(lock)],
                          capture_output=True, text=True)
    assert done.returncode == 1 and f"{lock}:1: not a 'name==version' line" in done.stderr


REAL_LOCK = REPO / "requirements" / "real-hosts.lock.txt"


def test_make_test_real_hosts_compiles_mmcv_once_then_installs_its_lock(project):
    """``make test-real-hosts`` builds the mmcv wheel (CPU kernels, two jobs) only while its torch has none, then
    installs .venv-real exactly from its own lock, checks it and runs tests/real_hosts without the OpenPCDet check."""
    shutil.copy(REAL_LOCK, project / "requirements" / REAL_LOCK.name)
    torch = lock_check.read_lock(REAL_LOCK)["torch"]
    wheels = f"build/mmcv-wheels/torch-{torch}"
    first = "\n".join(dry_run(project, "test-real-hosts")).replace("\\\n", "").splitlines()  # join continued lines
    build = [line for line in first if "pip wheel" in line]
    assert len(build) == 1 and build[0].startswith("MMCV_WITH_OPS=1 FORCE_CUDA=0 MAX_JOBS=2 ")
    assert f"--no-binary mmcv -w {wheels} mmcv==2.1.0" in build[0]
    (project / wheels).mkdir(parents=True)
    (project / wheels / ".built").write_text("")
    (project / ".venv-real" / "bin").mkdir(parents=True)
    (project / ".venv-real" / "bin" / "python").write_text("")
    again = dry_run(project, "test-real-hosts")
    assert not any("pip wheel" in line for line in again)
    assert [line for line in again if "pip install" in line] == [
        f".venv-real/bin/python -m pip install -q --no-deps --find-links {wheels} --only-binary mmcv "
        "-r requirements/real-hosts.lock.txt",
        ".venv-real/bin/python -m pip install -q --no-deps --no-build-isolation -e ."]
    assert again[-2:] == [".venv-real/bin/python requirements/check.py requirements/real-hosts.lock.txt",
                          '.venv-real/bin/python -m pytest tests/real_hosts -m "not slow and not openpcdet"']


def test_the_real_hosts_lock_pins_the_real_stack_and_no_torchvision():
    pins = lock_check.read_lock(REAL_LOCK)
    assert pins["torch"].startswith("2.13.0") and pins["mmcv"] == "2.1.0" and pins["mmdet"] == "3.3.0"
    assert pins["mmdet3d"] == "1.4.0" and pins["spconv"].startswith("2.3.") and "mmengine" in pins
    assert "torchvision" not in pins and "torchvision" not in lock_check.read_lock(REPO / "requirements" / "lock.txt")


def test_make_bench_runs_every_benchmark_script_and_refuses_an_unlisted_one(tmp_path):
    """``make bench`` runs ``benchmarks/run_all.py``: it lists every script of the folder (a new benchmark
    nobody added to its table stops it), and ``--only`` names an unknown one."""
    listed = subprocess.run([sys.executable, "benchmarks/run_all.py", "--list"], cwd=REPO, capture_output=True,
                            text=True, check=True).stdout
    scripts = sorted(p.name for p in (REPO / "benchmarks").glob("[!_]*.py") if p.name != "run_all.py")
    assert sorted(line.split()[0].removeprefix("benchmarks/") for line in listed.splitlines()) == scripts
    make = subprocess.run(["make", "-n", "bench"], cwd=REPO, capture_output=True, text=True, check=True).stdout
    assert "benchmarks/run_all.py" in make
    copy = tmp_path / "benchmarks"
    shutil.copytree(REPO / "benchmarks", copy)
    (copy / "new_one.py").write_text("print('hi')\n")
    ran = subprocess.run([sys.executable, str(copy / "run_all.py"), "--list"], capture_output=True, text=True)
    assert ran.returncode == 2 and "new_one" in ran.stderr
    ran = subprocess.run([sys.executable, "benchmarks/run_all.py", "--only", "nope"], cwd=REPO, capture_output=True,
                         text=True)
    assert ran.returncode == 2 and "unknown benchmark(s) nope" in ran.stderr
