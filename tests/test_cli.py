"""The command line: help, one-line errors with exit code 2, and the demo."""

import subprocess
import sys

import imageio.v3 as iio
import pytest

from shieldopt.cli import main


def run(*args):
    return subprocess.run([sys.executable, "-m", "shieldopt.cli", *args], capture_output=True, text=True)


def test_help_lists_commands():
    out = run("--help")
    assert out.returncode == 0 and "demo" in out.stdout
    out = run("demo", "--help")
    assert out.returncode == 0 and "--mode" in out.stdout and "--out" in out.stdout


@pytest.mark.parametrize("args", [["demo", "--mode", "extreme"], ["demo", "--seed", "x"],
                                  ["demo", "--max-steps", "0"], ["frobnicate"], ["demo", "--nope"]])
def test_bad_arguments_give_one_line_and_exit_2(args):
    out = run(*args)
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr


def test_unwritable_output_is_a_one_line_error(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["demo", "--max-steps", "2", "--out", str(blocker / "demo.gif")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("shieldopt demo: error:")


def test_demo_writes_a_gif(tmp_path):
    out = tmp_path / "demo.gif"
    assert main(["demo", "--mode", "hard", "--seed", "0", "--max-steps", "5", "--out", str(out)]) == 0
    frames = iio.imread(out, index=None)
    assert frames.shape[0] >= 2 and frames.shape[-1] == 3
    assert frames.std() > 0  # something was drawn
