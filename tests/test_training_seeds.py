"""Seed streams (shieldopt.seeds): one per purpose and mode, disjoint over the ranges in use, stable, recorded."""

import numpy as np
import pytest

from shieldopt import seeds

# The ranges in use, with room to spare: run seeds 0..20 (grids use 0..2); per run and mode up to 10^5
# training episodes (10^6 steps of at least 10 steps each), the fixed evaluation episodes (100, of which
# a run uses eval_episodes = 10), 1,000 test episodes and 1,000 verify episodes.
RUN_SEEDS = range(21)
COUNTS = {"train": 100_000, "eval": 100, "test": 1000, "verify": 1000}


def test_no_two_purposes_modes_or_run_seeds_share_an_episode_seed():
    chunks = [seeds.seed_array(purpose, mode, s, count)
              for purpose, count in COUNTS.items() for mode in seeds.MODES for s in RUN_SEEDS]
    everything = np.concatenate(chunks)
    assert len(everything) == len(RUN_SEEDS) * len(seeds.MODES) * sum(COUNTS.values())
    everything.sort()  # np.unique is far slower on uint64 than a sort and a comparison of neighbours
    assert not (everything[1:] == everything[:-1]).any()
    assert everything.max() < 2**63  # fits a signed 64-bit column


def test_streams_are_prefix_stable_and_deterministic():
    head = seeds.episode_seeds("train", "hard", 3, 10)
    assert seeds.episode_seeds("train", "hard", 3, 1000)[:10] == head
    assert seeds.episode_seeds("train", "hard", 3, 4, start=6) == head[6:]
    assert seeds.describe("train", "hard", 3)["first"] == head[0]
    assert seeds.seed_array("train", "hard", 3, 10).tolist() == head
    assert all(isinstance(s, int) and s >= 0 for s in head)


@pytest.mark.parametrize("args, message", [(("fit", "easy", 0, 1), "purpose"), (("train", "extreme", 0, 1), "mode"),
                                           (("train", "easy", -1, 1), "non-negative")])
def test_bad_streams_are_clear_errors(args, message):
    with pytest.raises(ValueError, match=message):
        seeds.episode_seeds(*args)


def test_workers_share_out_the_training_stream():
    pytest.importorskip("torch")
    import shieldopt
    from agents.workers import SeededEpisodes

    stream = seeds.episode_seeds("train", "easy", 5, 12)
    used = []
    for w in range(3):
        env = SeededEpisodes(shieldopt.make_env("easy"), "train", "easy", 5, worker=w, workers=3)
        mine = []
        for _ in range(4):
            mine.append(env.next_seed())
            env.reset()
        env.close()
        assert mine == stream[w::3]
        used += mine
    assert sorted(used) == sorted(stream)
    resumed = SeededEpisodes(shieldopt.make_env("easy"), "train", "easy", 5, worker=1, workers=3, episode=2)
    assert resumed.next_seed() == stream[2 * 3 + 1]
    resumed.close()
