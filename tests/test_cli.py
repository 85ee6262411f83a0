"""The command line: help, one-line errors with exit code 2, and the demo that shows the shield."""

import subprocess
import sys

import gymnasium
import imageio.v3 as iio
import numpy as np
import pytest

import shieldopt
from shieldopt import demo as demo_mod
from shieldopt.cli import main


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def colour_pixels(frame: np.ndarray, colour, tolerance: int = 30) -> int:
    """Pixels of `frame` within `tolerance` of `colour` in every channel (the GIF palette shifts colours)."""
    return int((np.abs(frame.astype(int) - np.array(colour)) <= tolerance).all(axis=-1).sum())


def test_help_lists_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(c in out for c in ("demo", "verify", "settings"))
    assert main(["demo", "--help"]) == 0
    out = capsys.readouterr().out
    assert all(f in out for f in ("--mode", "--out", "--policy", "--shield"))


@pytest.mark.parametrize("args", [["demo", "--mode", "extreme"], ["demo", "--seed", "x"],
                                  ["demo", "--max-steps", "0"], ["frobnicate"], ["demo", "--nope"],
                                  ["demo", "--shield", "magic"]])
def test_bad_arguments_give_one_line_and_exit_2(args, capsys):
    assert main(args) == 2
    one_error_line(capsys)


def test_unwritable_output_is_a_one_line_error(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["demo", "--max-steps", "2", "--out", str(blocker / "demo.gif")]) == 2
    assert one_error_line(capsys).startswith("shieldopt demo: error:")


@pytest.mark.parametrize("name, data", [("missing.npz", None), ("model.pt", b"\x00not a checkpoint"),
                                        ("weights.npz", b"not a zip")])
def test_a_missing_or_corrupt_policy_is_a_one_line_error(tmp_path, capsys, name, data):
    path = tmp_path / name
    if data is not None:
        path.write_bytes(data)
    assert main(["demo", "--max-steps", "2", "--policy", str(path), "--out", str(tmp_path / "d.gif")]) == 2
    assert one_error_line(capsys).startswith("shieldopt demo: error:")
    assert not (tmp_path / "d.gif").exists()


def test_a_nan_observation_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    class NaNObservation(gymnasium.ObservationWrapper):
        def observation(self, obs):
            return obs * np.nan

    make_env = shieldopt.make_env
    monkeypatch.setattr(shieldopt, "make_env", lambda *a, **k: NaNObservation(make_env(*a, **k)))
    assert main(["demo", "--max-steps", "2", "--out", str(tmp_path / "d.gif")]) == 2
    assert "NaN" in one_error_line(capsys)


def test_the_demo_draws_the_shields_rollouts_margin_and_interventions(tmp_path, capsys):
    out = tmp_path / "demo.gif"
    assert main(["demo", "--mode", "hard", "--seed", "0", "--max-steps", "12", "--out", str(out)]) == 0
    assert "decisions changed by the shield" in capsys.readouterr().out
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 13 and frames.shape[-1] == 3  # a frame per decision, and the last state
    height = frames.shape[1] - demo_mod.STRIP
    # Every decision frame has the executed roll-out on the road and the other candidates' beside it.
    for frame in frames[:-1]:
        assert colour_pixels(frame[:height], demo_mod.EXECUTED) > 50
    assert max(colour_pixels(f[:height], demo_mod.SKIPPED, 15) + colour_pixels(f[:height], demo_mod.CERTIFIED)
               + colour_pixels(f[:height], demo_mod.UNCERTIFIED) for f in frames[:-1]) > 50
    # The text strip carries the margin in green; an intervention frames the road in red.
    text = slice(0, frames.shape[2] - 340)  # left of the legend
    assert all(colour_pixels(f[height:, text], demo_mod.CERTIFIED) > 0 for f in frames[:-1])
    assert any(colour_pixels(f[:3], demo_mod.INTERVENTION) > 500 for f in frames[:-1])


def test_candidate_rollouts_are_the_shields_predictions():
    env = shieldopt.make_env("hard", seed=3)
    env.reset()
    shield = shieldopt.Shield("optimisation")
    decision = shield.certify_action(env, 3)
    rollouts, ghosts = demo_mod.candidate_rollouts(shield, env, decision)
    assert sorted(a for a, _, _ in rollouts) == list(shieldopt.ACTIONS)
    executed = [path for a, path, colour in rollouts if colour == demo_mod.EXECUTED]
    assert len(executed) == 1
    ego = env.unwrapped.vehicle
    start = executed[0][:, 0]
    assert np.allclose(start, ego.position, atol=1e-6)  # from the ego's present position
    n_steps = shield.settings.horizon * shield.predictor.spec.steps_per_action
    assert executed[0].shape == (2, n_steps + 1)
    assert executed[0][0, -1] > start[0]  # and forward along the road
    assert ghosts[0][:2] == tuple(executed[0][:, -1]) and len(ghosts) > 1  # the ego's end pose, and neighbours'


def test_the_rule_based_driver_without_a_shield_is_an_option(tmp_path, capsys):
    out = tmp_path / "rule.gif"
    assert main(["demo", "--policy", "rule", "--shield", "none", "--max-steps", "5", "--out", str(out)]) == 0
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 6 and frames.std() > 0
    assert colour_pixels(frames[0][:-demo_mod.STRIP], demo_mod.EXECUTED) == 0  # no shield, no roll-outs


@pytest.mark.slow
def test_the_console_command_gives_one_line_errors():
    out = subprocess.run([sys.executable, "-m", "shieldopt.cli", "demo", "--mode", "extreme"],
                         capture_output=True, text=True)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
