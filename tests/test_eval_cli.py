"""``bfr eval kitti``: table and JSON on the test vectors, bad-input errors naming file and line."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

import bfr
from bfr.cli import main
from bfr.data.errors import DataFormatError


def test_set_a_table_and_json(kitti_eval_vectors, tmp_path, capsys):
    root = kitti_eval_vectors / "set_a"
    out = tmp_path / "res.json"
    assert main(["eval", "kitti", "--gt", str(root / "gt"), "--dt", str(root / "dt"), "--json", str(out)]) == 0
    expected_text = (root / "expected.txt").read_text()
    assert capsys.readouterr().out == expected_text.split("\n\n{")[0] + "\n"
    got, expected = json.loads(out.read_text()), json.loads((root / "expected.json").read_text())
    assert sorted(got) == sorted(expected)
    assert all(abs(got[k] - expected[k]) < 1e-4 for k in expected)


@pytest.fixture()
def small(kitti_eval_vectors, tmp_path):
    """The first 30 frames of set_b copied to tmp (gt/, dt/)."""
    src = kitti_eval_vectors / "set_b"
    for part in ("gt", "dt"):
        (tmp_path / part).mkdir()
        for i in range(30):
            shutil.copy(src / part / f"{i:06d}.txt", tmp_path / part / f"{i:06d}.txt")
    return tmp_path


def run(root, *extra):
    return main(["eval", "kitti", "--gt", str(root / "gt"), "--dt", str(root / "dt"), "--classes", "Car", *extra])


def test_ids_differ_between_folders(small):
    (small / "dt" / "000007.txt").unlink()
    with pytest.raises(DataFormatError, match=r"frame ids differ .* 1 only in the ground truth \(e.g. 000007\)"):
        run(small)
    ids = small / "ids.txt"
    ids.write_text("000001\n000007\n")
    with pytest.raises(DataFormatError, match=r"dt: 1 frame\(s\) listed in .*ids.txt have no file here, e.g. 000007"):
        run(small, "--ids", str(ids))
    ids.write_text("000001\n000002\n")
    assert run(small, "--ids", str(ids)) == 0


def test_result_file_with_15_columns(small):
    path = small / "dt" / "000003.txt"
    lines = [" ".join(line.split()[:15]) for line in path.read_text().splitlines()]
    path.write_text("\n" + "\n".join(lines) + "\n")
    with pytest.raises(DataFormatError, match=r"000003.txt:2: a result file needs 16 columns .* got 15"):
        run(small)


def test_non_numeric_field(small):
    path = small / "dt" / "000004.txt"
    lines = path.read_text().splitlines()
    tokens = lines[0].split()
    tokens[9] = "wide"
    path.write_text("\n".join([" ".join(tokens)] + lines[1:]) + "\n")
    with pytest.raises(DataFormatError, match=r"000004.txt:1: column 10 \(width\) is not a number: 'wide'"):
        run(small)


def test_negative_dimensions_name_file_and_line(small):
    path = small / "dt" / "000005.txt"
    lines = path.read_text().splitlines()
    assert len(lines) >= 2
    tokens = lines[1].split()
    tokens[8] = "-1.50"  # height
    path.write_text(lines[0] + "\n\n" + " ".join(tokens) + "\n" + "\n".join(lines[2:]) + "\n")
    with pytest.raises(DataFormatError, match=r"000005.txt:3: .*negative dimensions"):
        run(small)


def test_compare_with_itself(small, tmp_path, capsys):
    out = tmp_path / "cmp.json"
    assert run(small, "--compare", str(small / "dt"), "--bootstrap", "50", "--json", str(out)) == 0
    boot = json.loads(out.read_text())["paired_bootstrap"]
    assert (boot["delta"], boot["lo"], boot["hi"]) == (0.0, 0.0, 0.0)
    assert "95% bootstrap CI [+0.0000, +0.0000]" in capsys.readouterr().out


def test_command_runs_without_torch(kitti_eval_vectors):
    """``bfr eval kitti`` (the command, in a fresh interpreter) prints the reference table and never loads
    torch: the package root, ``bfr.data``, the KITTI reader and the CLI import it only where tensors are made.
    Nor does it load the other commands' modules (the corruption suite pulls in scipy)."""
    root = kitti_eval_vectors / "set_a"
    code = ("import sys; from bfr.cli import main\n"
            f"rc = main(['eval', 'kitti', '--gt', {str(root / 'gt')!r}, '--dt', {str(root / 'dt')!r}])\n"
            "print('torch loaded:', 'torch' in sys.modules, 'bfr.corrupt' in sys.modules, 'rc:', rc)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    table, status = out.rsplit("torch loaded:", 1)
    assert status.split() == ["False", "False", "rc:", "0"]
    assert table == (root / "expected.txt").read_text().split("\n\n{")[0] + "\n"


def test_public_names_load_on_use():
    """``import bfr`` stays torch-free; its public names resolve to their defining modules on first use."""
    code = ("import sys, bfr\n"
            "print('torch' in sys.modules, 'attach' in dir(bfr))\n"
            "from bfr.attach import attach; from bfr.config import RepairConfig\n"
            "print(bfr.attach is attach, bfr.RepairConfig is RepairConfig, 'torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "True", "True", "True", "True"]
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        bfr.no_such_name
