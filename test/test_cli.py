"""The ``liapq`` command: optimum, train, and user mistakes (exit 2, one line, no traceback)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest


REPO_ROOT = Path(__file__).resolve().parents[1]

PAPER_YAML = """\
/**:
  ros__parameters:
    width: 8
    height: 8
    obstacles: []
    starts: [0, 0, 7, 0]
    goals: [7, 4, 0, 4]
    success_probability: {p}
    step_reward: -0.04
    collision_reward: -0.3
    discount: 0.9
"""

SUMMARY_KEYS = {"algorithm", "seed", "halted", "trials", "iterations", "v_star_start", "v_pi_start",
                "expected_steps_star", "expected_steps_pi", "final_policies_missing", "wall_s"}


def paper_file(tmp_path, p):
    path = tmp_path / f"paper_{p}.yaml"
    path.write_text(PAPER_YAML.format(p=p))
    return path


def run_subprocess(args, cwd):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "liapq_ros.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)


# --------------------------------------------------------------------------------------
# optimum
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("p, value, steps", [(0.99, -0.27711, 11.211), (0.8, -0.31412, 14.764)])
def test_optimum_gives_the_paper_numbers(tmp_path, cli, p, value, steps):
    status, out, err = cli(["optimum", "--params-file", str(paper_file(tmp_path, p)), "--json"])
    assert status == 0, err
    result = json.loads(out)
    assert round(result["v_star_start"], 5) == value
    assert round(result["expected_steps_star"], 3) == steps
    assert result["discount"] == 0.9 and result["success_probability"] == p
    assert result["num_robots"] == 2 and result["joint_states"] == 64 ** 2


def test_optimum_text_output(tmp_path, cli):
    status, out, _ = cli(["optimum", "--params-file", str(paper_file(tmp_path, 0.8))])
    assert status == 0
    assert "-0.31412" in out and "14.764" in out


def test_optimum_set_overrides_the_file(tmp_path, cli):
    path = paper_file(tmp_path, 0.99)
    status, out, _ = cli(["optimum", "--params-file", str(path), "--set",
                          "success_probability=0.8", "--json"])
    assert status == 0
    assert round(json.loads(out)["v_star_start"], 5) == -0.31412


@pytest.mark.ros
def test_optimum_in_a_subprocess(tmp_path):
    proc = run_subprocess(["optimum", "--params-file", str(paper_file(tmp_path, 0.99)), "--json"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert round(result["v_star_start"], 5) == -0.27711
    assert round(result["expected_steps_star"], 3) == 11.211


# --------------------------------------------------------------------------------------
# train
# --------------------------------------------------------------------------------------
def test_train_json_and_output_files(tmp_path, cli):
    out_dir = tmp_path / "run"
    status, out, err = cli(["train", "--json", "--out", str(out_dir), "--max-trials", "5",
                            "--set", "seed=2"])
    assert status == 0, err
    summary = json.loads(out)
    assert SUMMARY_KEYS <= set(summary)
    assert summary["algorithm"] == "liapq" and summary["seed"] == 2
    assert summary["trials"] == 5 and summary["halt_reason"] == "max_trials" and summary["halted"] is False
    assert summary["iterations"] > 0
    assert summary["v_pi_start"] <= summary["v_star_start"] + 1e-12
    assert sorted(p.name for p in out_dir.iterdir()) == [
        "robot_0_tables.npz", "robot_1_tables.npz", "summary.json", "team.png", "trials.csv"]
    saved = json.loads((out_dir / "summary.json").read_text())
    assert {k: v for k, v in saved.items() if k != "wall_s"} == {k: v for k, v in summary.items() if k != "wall_s"}
    with open(out_dir / "trials.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["trial"]) for r in rows] == [1, 2, 3, 4, 5]
    assert int(rows[-1]["iterations"]) == summary["iterations"]
    assert float(rows[-1]["v_pi_start"]) == summary["v_pi_start"]
    for robot in (0, 1):
        with np.load(out_dir / f"robot_{robot}_tables.npz", allow_pickle=False) as arrays:
            assert len(arrays["states"]) == summary["known_states"][robot]


def test_train_without_matplotlib_writes_every_result_but_the_picture(tmp_path, cli, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)        # import matplotlib raises ImportError
    out_dir = tmp_path / "run"
    status, out, err = cli(["train", "--json", "--out", str(out_dir), "--max-trials", "5"])
    assert status == 0, err
    assert sorted(p.name for p in out_dir.iterdir()) == [
        "robot_0_tables.npz", "robot_1_tables.npz", "summary.json", "trials.csv"]
    assert "team.png not drawn: matplotlib is not installed" in err and "Traceback" not in err
    assert json.loads(out)["trials"] == 5


def test_train_is_reproducible(tmp_path, cli):
    args = ["train", "--json", "--max-trials", "4", "--set", "algorithm=iapq"]
    _, first, _ = cli(args)
    _, second, _ = cli(args)
    a, b = json.loads(first), json.loads(second)
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b and a["algorithm"] == "iapq"


def test_train_text_output(cli):
    status, out, _ = cli(["train", "--max-trials", "2"])
    assert status == 0
    assert "algorithm liapq" in out and "trials 2" in out


# --------------------------------------------------------------------------------------
# User mistakes: exit 2, one line on stderr naming the parameter or file, nothing written
# --------------------------------------------------------------------------------------
BAD_SETS = [
    (["--set", "starts=[9, 9, 4, 0]"], "starts"),               # start off the grid
    (["--set", "obstacles=[0, 0]"], "starts"),                  # start on an obstacle
    (["--set", "goals=[1, 1, 1, 1]"], "goals"),                 # shared goals
    (["--set", "success_probability=0"], "success_probability"),
    (["--set", "success_probability=1.5"], "success_probability"),
    (["--set", "discount=1"], "discount"),
    (["--set", "memory=4", "--set", "sample_size=5"], "sample_size"),
    (["--set", "algorithm=sarsa"], "algorithm"),
    (["--set", "bogus_parameter=1"], "bogus_parameter"),
    (["--set", "memory=true"], "memory"),
    (["--set", "memory"], "--set"),
]


def assert_one_line_error(status, err, name):
    assert status == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert name in lines[0]
    assert "Traceback" not in err


@pytest.mark.parametrize("command", ["train", "optimum"])
@pytest.mark.parametrize("args, name", BAD_SETS, ids=[name + str(i) for i, (_, name) in enumerate(BAD_SETS)])
def test_bad_parameters_exit_2_with_one_line(tmp_path, cli, command, args, name):
    out_dir = tmp_path / "out"
    extra = ["--out", str(out_dir)] if command == "train" else []
    status, out, err = cli([command, *args, *extra])
    assert_one_line_error(status, err, name)
    assert out == ""
    assert not out_dir.exists()


def test_malformed_yaml_file(tmp_path, cli):
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    starts: [0, 0\n")
    out_dir = tmp_path / "out"
    status, _, err = cli(["train", "--params-file", str(bad), "--out", str(out_dir)])
    assert_one_line_error(status, err, str(bad))
    assert not out_dir.exists()


def test_missing_file(tmp_path, cli):
    missing = tmp_path / "missing.yaml"
    out_dir = tmp_path / "out"
    status, _, err = cli(["train", "--params-file", str(missing), "--out", str(out_dir)])
    assert_one_line_error(status, err, str(missing))
    assert not out_dir.exists()


def test_bad_parameter_in_a_file(tmp_path, cli):
    path = tmp_path / "p.yaml"
    path.write_text(textwrap.dedent("""\
        /**:
          ros__parameters:
            starts: [0, 0, 0, 9]
        """))
    status, _, err = cli(["optimum", "--params-file", str(path)])
    assert_one_line_error(status, err, "starts")


def test_argparse_errors_are_one_line(cli):
    status, _, err = cli(["train", "--max-trials", "many"])
    assert_one_line_error(status, err, "--max-trials")
    status, _, err = cli(["no-such-command"])
    assert status == 2 and "Traceback" not in err


@pytest.mark.parametrize("args, name", [
    (["train", "--set", "discount=1"], "discount"),
    (["train", "--params-file", "does/not/exist.yaml"], "does/not/exist.yaml"),
])
@pytest.mark.ros
def test_bad_input_in_a_subprocess(tmp_path, args, name):
    out_dir = tmp_path / "out"
    proc = run_subprocess([*args, "--out", str(out_dir)], tmp_path)
    assert_one_line_error(proc.returncode, proc.stderr, name)
    assert proc.stdout == ""
    assert not out_dir.exists()
