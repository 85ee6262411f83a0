"""The public API: the shield, its settings, the wrapper and the env at the package's top level."""

import subprocess
import sys

import pytest

import shieldopt


def test_the_shield_classes_are_at_the_top_level():
    from shieldopt.shield import Shield, ShieldSettings
    from shieldopt.wrapper import ShieldWrapper

    assert shieldopt.Shield is Shield and shieldopt.ShieldSettings is ShieldSettings
    assert shieldopt.ShieldWrapper is ShieldWrapper
    assert {"Shield", "ShieldSettings", "ShieldWrapper", "make_env"} <= set(shieldopt.__all__) & set(dir(shieldopt))
    with pytest.raises(AttributeError, match="no attribute 'Sheild'"):
        shieldopt.Sheild  # noqa: B018


def test_the_readme_snippet_runs_on_the_top_level_names():
    shield = shieldopt.Shield("optimisation", horizon=7, d_min=0.5)
    assert shield.settings == shieldopt.ShieldSettings(horizon=7, d_min=0.5)
    env = shieldopt.ShieldWrapper(shieldopt.make_env("hard", seed=0), shield)
    env.reset()
    _, _, _, _, info = env.step(3)
    cert = info["shield"]
    assert cert["horizon"] == 7 and cert["d_min"] == 0.5 and cert["proposed"] == 3 and cert["executed"] in shieldopt.ACTIONS
    assert isinstance(cert["certified"], bool)


@pytest.mark.slow
def test_importing_the_package_does_not_load_the_shield():
    code = ("import sys, shieldopt; heavy = [m for m in ('casadi', 'osqp', 'highway_env', 'torch', 'shieldopt.shield') "
            "if m in sys.modules]; print(heavy); shieldopt.Shield; print('casadi' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["[]", "True"]
