"""Episode seeds: one derived stream per purpose and traffic mode, so that no two uses share an episode.

A run's `seed` alone used to set its episodes (`seed·10⁶ + i`), so training,
evaluation, testing and verification replayed each other's episodes whenever
their offsets met. Here every (purpose, mode, seed) triple has its own
`numpy.random.SeedSequence`, whose spawn key names the purpose and the mode,
and episode i of that stream resets the env with the stream's i-th 63-bit
word. Streams are prefix-stable: the first n seeds do not depend on how many
are drawn, so a resumed run continues the same list. Distinct streams are
independent hashes; among the ~10⁷ seeds in use (see tests) a repeat has
probability below 10⁻⁵, and the tests check that there is none.
"""

from __future__ import annotations

import numpy as np

PURPOSES = ("train", "eval", "test", "verify")
MODES = ("easy", "medium", "hard")
_MASK = np.uint64((1 << 63) - 1)  # non-negative in a signed 64-bit integer (csv, pandas, JSON readers)


def stream(purpose: str, mode: str, seed: int) -> np.random.SeedSequence:
    """The SeedSequence of one purpose and mode of a run with base seed `seed`."""
    if purpose not in PURPOSES:
        raise ValueError(f"unknown seed purpose {purpose!r}; expected one of {list(PURPOSES)}")
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; expected one of {list(MODES)}")
    if int(seed) < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    return np.random.SeedSequence(int(seed), spawn_key=(PURPOSES.index(purpose), MODES.index(mode)))


def seed_array(purpose: str, mode: str, seed: int, count: int, start: int = 0) -> np.ndarray:
    """Reset seeds of episodes start, ..., start + count - 1 of the (purpose, mode, seed) stream, as uint64."""
    if count < 0 or start < 0:
        raise ValueError(f"count and start must be non-negative, got {count} and {start}")
    return stream(purpose, mode, seed).generate_state(start + count, np.uint64)[start:] & _MASK


def episode_seeds(purpose: str, mode: str, seed: int, count: int, start: int = 0) -> list[int]:
    """`seed_array` as Python ints, what env.reset(seed=...) and JSON summaries take."""
    return [int(w) for w in seed_array(purpose, mode, seed, count, start)]


def describe(purpose: str, mode: str, seed: int) -> dict:
    """What a summary records about a stream: enough to regenerate it, and its first seed to check it."""
    return {"purpose": purpose, "mode": mode, "seed": int(seed),
            "derivation": f"SeedSequence({int(seed)}, spawn_key=({PURPOSES.index(purpose)}, {MODES.index(mode)}))"
                          ".generate_state(n, uint64)[i] & (2**63 - 1)",
            "first": episode_seeds(purpose, mode, seed, 1)[0]}
