"""A kinematics observation that equals highway-env's, computed without pandas.

highway-env's `KinematicObservation.observe` builds a DataFrame per step, which
costs more than half of an env step. `FastKinematicObservation` selects the same
objects through the same road query, in the same order, and applies the same
affine normalisation and clipping, with numpy on a (rows × features) array.
`benchmarks/bench_env.py` and `tests/test_observation.py` check the equality.
"""

from __future__ import annotations

import numpy as np
from highway_env.envs.common.observation import KinematicObservation
from highway_env.vehicle.kinematics import Vehicle

SUPPORTED_FEATURES = ("presence", "x", "y", "vx", "vy")


class FastKinematicObservation(KinematicObservation):
    """Drop-in replacement for highway-env's kinematics observation (sorted order only)."""

    def __init__(self, env, **kwargs) -> None:
        super().__init__(env, **kwargs)
        unknown = [f for f in self.features if f not in SUPPORTED_FEATURES]
        if unknown:
            raise ValueError(f"fast observation does not support features {unknown}")
        if self.order != "sorted":
            raise ValueError(f"fast observation supports order='sorted' only, not {self.order!r}")
        if self.observe_intentions:
            raise ValueError("fast observation does not support observe_intentions")
        # KinematicObservation.space() builds a new gymnasium Box on every call (about a fifth of an
        # observation's cost); its shape and dtype are fixed by the features and the vehicle count.
        space = self.space()
        self._shape, self._dtype = space.shape, space.dtype

    @staticmethod
    def _state(o) -> np.ndarray:
        # Vehicles report their velocity; static road objects report zero, as in to_dict().
        vx, vy = o.velocity if isinstance(o, Vehicle) else (0.0, 0.0)
        return np.array([1.0, o.position[0], o.position[1], vx, vy])

    def observe(self) -> np.ndarray:
        shape = self._shape
        if not self.env.road:
            return np.zeros(shape)
        ego = self.observer_vehicle
        close = self.env.road.close_objects_to(
            ego, self.env.PERCEPTION_DISTANCE, count=self.vehicles_count - 1,
            see_behind=self.see_behind, sort=True, vehicles_only=not self.include_obstacles)
        close = close[-self.vehicles_count + 1:] if close else []
        ego_state = self._state(ego)
        rows = np.zeros((1 + len(close), 5))
        rows[0] = ego_state
        for i, o in enumerate(close, start=1):
            rows[i] = self._state(o)
            rows[i, 1:] -= ego_state[1:]  # neighbours are relative to the ego
        columns = [SUPPORTED_FEATURES.index(f) for f in self.features]
        obs = rows[:, columns]
        if self.normalize:
            if not self.features_range:
                self.normalize_obs({})  # let highway-env fill in its default ranges
            for j, feature in enumerate(self.features):
                if feature in self.features_range:
                    lo, hi = self.features_range[feature]
                    obs[:, j] = -1.0 + (obs[:, j] - lo) * 2.0 / (hi - lo)
                    if self.clip:
                        obs[:, j] = np.clip(obs[:, j], -1, 1)
        out = np.zeros(shape)
        out[: obs.shape[0]] = obs
        return out.astype(self._dtype)
