"""The README's quickstart runs as written: ``examples/quickstart.py`` in a fresh interpreter on the installed
package, and the README shows exactly that file's code."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "quickstart.py"
README = ROOT / "README.md"


def example_code() -> str:
    """The example from its first import on (what the README shows)."""
    text = EXAMPLE.read_text()
    return text[text.index("\nimport ") + 1:].strip()


def readme_quickstart() -> str:
    """The first ``python`` block of the README's "Quickstart" section."""
    text = README.read_text()
    section = text[text.index("\n## Quickstart"):]
    section = section[:section.index("\n## ", 1)]
    match = re.search(r"```python\n(.*?)\n```", section, re.S)
    assert match, "the README's Quickstart section has no ```python block"
    return match.group(1).strip()


@pytest.fixture(scope="module")
def printed() -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, str(EXAMPLE)], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_readme_shows_the_example_verbatim():
    assert readme_quickstart() == example_code()


def test_identity_certificate_holds_before_training(printed):
    line = next(line for line in printed.splitlines() if line.startswith("identity"))
    assert line.startswith("identity certificate: ") and "bitwise equal to the host" in line, line
    assert "FAILED" not in printed


def test_trainable_parameters_are_the_repair_only(printed):
    # BFR-CL of PointFusionHost: 130,435 repair parameters beside the host's frozen 491,377 (BENCHMARKS.md).
    assert "trainable params: 130,435 || all params: 621,812 ||" in printed


def test_a_training_step_changes_only_the_repair(printed):
    match = re.search(r"loss ([\d.]+); host tensors unchanged: (\w+); repair tensors changed: (\d+) of (\d+)",
                      printed)
    assert match, printed
    loss, host_same, moved, total = float(match[1]), match[2], int(match[3]), int(match[4])
    assert loss > 0 and host_same == "True"
    assert 0 < moved <= total


def test_the_saved_repair_reloads_onto_the_bare_host(printed):
    assert "reloaded repair reproduces the trained outputs: True" in printed
