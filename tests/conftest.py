import os

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import shieldopt  # noqa: E402
from shieldopt.traffic import MergeHDV  # noqa: E402


def place(env, lane_index, longitudinal, speed, cls=MergeHDV, **kwargs):
    """Add a vehicle of `cls` on `lane_index` at `longitudinal`, heading along the lane."""
    base = env.unwrapped
    lane = base.road.network.get_lane(lane_index)
    v = cls(base.road, lane.position(longitudinal, 0.0), heading=lane.heading_at(longitudinal),
            speed=speed, **kwargs)
    base.road.vehicles.append(v)
    return v


def move_ego(env, lane_index, longitudinal, speed):
    """Put the ego at `longitudinal` on `lane_index` with `speed`, target lane and speed to match."""
    ego = env.unwrapped.vehicle
    lane = env.unwrapped.road.network.get_lane(lane_index)
    ego.position = lane.position(longitudinal, 0.0)
    ego.heading = lane.heading_at(longitudinal)
    ego.speed = speed
    ego.on_state_update()
    ego.target_lane_index = ego.lane_index
    return ego


# The slow tier of the test files owned elsewhere, by test function (every parametrisation):
# those that start a subprocess or took more than about 5 s (`pytest --durations=0`).
# Tests in the other files carry `@pytest.mark.slow` themselves.
SLOW_TESTS = {
    "tests/test_agents.py::test_tiny_training_saves_and_loads",
    "tests/test_agents.py::test_resume_after_kill_reproduces_the_step_counter",  # subprocess
    "tests/test_agents.py::test_bad_training_arguments_are_one_line_exit_2",  # subprocess
    "tests/test_experiments.py::test_a_chain_trains_every_stage_from_the_one_before",
    "tests/test_experiments.py::test_finished_stages_are_skipped_and_a_lost_stage_is_redone",
    "tests/test_experiments.py::test_report_pools_the_test_episodes",
    "tests/test_experiments.py::test_bad_arguments_exit_2",  # subprocess
    "tests/test_provenance.py::test_git_revision_is_the_imported_checkouts_not_the_working_directorys",  # subprocess
    "tests/test_training_bench.py::test_bench_training_compares_the_defaults_with_the_baseline",
    "tests/test_backup_plan.py::test_from_certified_states_the_plan_keeps_every_gap_for_30_s",
    "tests/test_predictor.py::test_the_compiled_model_matches_the_virtual_machine",
    "tests/test_predictor.py::test_ego_prediction_matches_the_simulator",  # with the next, its fixture's 8 s
    "tests/test_predictor.py::test_neighbour_prediction_is_close_without_lane_changes",
    "tests/test_fastsim.py::test_fast_and_stock_episodes_are_identical_over_many_seeds",
    "tests/test_fastsim.py::test_fast_and_stock_episodes_are_identical_under_the_shields",
    "tests/test_agents_workers.py::test_evaluation_in_its_worker_gives_the_inline_result",
    "tests/test_observation.py::test_fast_observation_equals_highway_env",
    "tests/test_shield.py::test_a_decision_does_not_depend_on_the_ones_before_it",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid.split("[")[0] in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)


@pytest.fixture
def empty_env():
    """A hard-mode env with no HDVs, reset with seed 0, for hand-made states."""
    env = shieldopt.make_env("hard", seed=0, hdv_count=0)
    env.reset()
    yield env
    env.close()


@pytest.fixture
def rng():
    return np.random.default_rng(0)
