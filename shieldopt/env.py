"""The on-ramp merging scenario of SPEC §1 as a highway-env `AbstractEnv`."""

from __future__ import annotations

import functools
import math

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import DiscreteMetaAction
from highway_env.envs.common.observation import KinematicObservation

from shieldopt import config as cfg
from shieldopt import scenario
from shieldopt.observation import FastKinematicObservation
from shieldopt.road import build_road
from shieldopt.traffic import FastMergeEgo, FastMergeHDV, MergeEgo, MergeHDV, sample_drivers, spawn_vehicles

HEADWAY_FLOOR = 0.1  # [m] keeps log(d_head / (t_h v)) finite when vehicles touch
LATERAL_MARGIN = 0.5  # [m] added to the half-widths when deciding that two vehicles overlap laterally
FINISH_MIN_GAP = 1.0  # [m] a bumper gap below this at the finish line counts as a collision under way


class MergeActions(DiscreteMetaAction):
    """highway-env's five meta-actions, driving a `MergeEgo` (which accepts shield overrides)."""

    @property
    def vehicle_class(self):
        ego_class = FastMergeEgo if self.env.config["fast_simulation"] else MergeEgo
        return functools.partial(ego_class, target_speeds=self.target_speeds)


class MergeEnv(AbstractEnv):
    """One ego among IDM/MOBIL human drivers on a highway on-ramp.

    Actions: 0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER.
    Observation: `observation_vehicles` rows of [presence, x, y, vx, vy], the
    ego's row absolute and the others relative to it, normalised as highway-env does.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, mode: str = "easy", seed: int | None = None, render_mode: str | None = None,
                 config: dict | None = None, **overrides) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; expected one of {self.metadata['render_modes']}")
        self._pending_seed = None
        self.policy_steps = 0
        super().__init__(config={"mode": mode, **(config or {}), **overrides}, render_mode=render_mode)
        self._pending_seed = seed  # the first reset() without a seed uses this one

    # ----------------------------------------------------------------- config
    @classmethod
    def default_config(cls) -> dict:
        base = super().default_config()
        for key in ("observation", "action", "other_vehicles_type"):
            base.pop(key)  # built from this env's own keys in define_spaces()
        return {**base, **cfg.defaults()}

    def configure(self, config: dict | None) -> None:
        overrides = cfg.validate(config or {})
        merged = {**self.config, **overrides}
        if merged["simulation_frequency"] % merged["policy_frequency"]:
            raise ValueError("config key 'policy_frequency' must divide 'simulation_frequency', got "
                             f"{merged['policy_frequency']} and {merged['simulation_frequency']}")
        super().configure(overrides)

    @property
    def PERCEPTION_DISTANCE(self) -> float:  # read by highway-env's observations [m]
        return self.config["perception_distance"]

    def define_spaces(self) -> None:
        observation_class = FastKinematicObservation if self.config["fast_observation"] else KinematicObservation
        self.observation_type = observation_class(self, **self.observation_settings())
        self.action_type = MergeActions(self, target_speeds=self.config["target_speeds"])
        # Normalised and clipped, every feature lies in [-1, 1] (presence in {0, 1}).
        self.observation_space = spaces.Box(-1.0, 1.0, self.observation_type.space().shape, np.float32)
        self.action_space = self.action_type.space()

    def observation_settings(self) -> dict:
        """Keyword arguments of highway-env's KinematicObservation for this scenario."""
        return {
            "vehicles_count": self.config["observation_vehicles"],
            "features": ["presence", "x", "y", "vx", "vy"],
            "features_range": {k: list(v) for k, v in self.config["features_range"].items()},
            "absolute": False,
            "normalize": True,
            "clip": True,
            "see_behind": True,
            "order": "sorted",
            "include_obstacles": True,
        }

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None and self._pending_seed is not None:
            seed = self._pending_seed
        self._pending_seed = None
        obs, _ = super().reset(seed=seed, options=options)
        return obs, self._info(obs, action=None)

    def _reset(self) -> None:
        c = self.config
        fast = c["fast_simulation"]
        self.road = build_road(c["segment_lengths"], c["speed_limit"], self.np_random,
                               connected_leaders=c["connected_leaders"],
                               record_history=c["show_trajectories"], fast=fast)
        lo, hi = scenario.MODES[c["mode"]]
        self.hdv_count = c["hdv_count"] if c["hdv_count"] is not None else int(self.np_random.integers(lo, hi + 1))
        self.vehicle = spawn_vehicles(self.road, self.action_type.vehicle_class, self.hdv_count,
                                      self.np_random, spacing=c["spawn_spacing"], noise=c["spawn_noise"],
                                      speed_range=tuple(c["initial_speed_range"]),
                                      hdv_class=FastMergeHDV if fast else MergeHDV)
        for v in self.road.vehicles[1:]:
            v.retry_stopped_merge = c["retry_stopped_merge"]
            v.keeps_clear = c["drivers"] in ("family-clear", "family-safe")  # draws nothing: the same drivers as "family"
            v.safe_entries = c["drivers"] == "family-safe"
        if c["drivers"] != "nominal":  # drawn after the spawn, so a seed places the same traffic either way
            sample_drivers(self.road.vehicles[1:], self.np_random)
        self.ego_start_lane = scenario.lane_number(self.vehicle.lane_index)
        self.policy_steps = 0

    # ------------------------------------------------------------------- step
    def step(self, action):
        if self.road is None or self.vehicle is None:
            raise RuntimeError("call reset() before step()")
        action = self._check_action(action)
        self.time += 1 / self.config["policy_frequency"]
        self._simulate(action)
        self.policy_steps += 1
        obs = self.observation_type.observe()
        rewards = self._rewards(action)
        reward = self._weighted(rewards)
        terminated = self._is_terminated()
        truncated = self._is_truncated() and not terminated
        info = self._info(obs, action, rewards)
        return obs, reward, terminated, truncated, info

    def _check_action(self, action) -> int:
        if isinstance(action, np.ndarray) and action.size == 1:
            action = action.reshape(()).item()  # SB3 and vector envs pass 0-d or 1-element arrays
        try:
            value = int(action)
        except (TypeError, ValueError):
            raise ValueError(f"action must be an integer in 0..{self.action_space.n - 1}, got {action!r}") from None
        if value != action or not 0 <= value < self.action_space.n:
            raise ValueError(f"action must be an integer in 0..{self.action_space.n - 1}, got {action!r}")
        return value

    # ---------------------------------------------------------------- rewards
    def _rewards(self, action) -> dict[str, float]:
        """The five reward terms of the paper's Eq. (3)-(8), unweighted."""
        c, ego = self.config, self.vehicle
        v = float(ego.speed)
        v_min, v_max = c["reward_speed_range"]
        x_end = scenario.merge_end_x(c["segment_lengths"])
        merge_length = c["segment_lengths"][2]
        if tuple(ego.lane_index) == scenario.MERGE_LANE:
            merge = -math.exp(-((ego.position[0] - x_end) ** 2) / (10 * merge_length))
        else:
            merge = 0.0
        headway = min(math.log(self.headway_distance() / (c["headway_time"] * v)), 0.0) if v > 0 else 0.0
        return {
            "collision": -1.0 if ego.crashed else 0.0,
            "speed": float(np.clip((v - v_min) / (v_max - v_min), 0.0, 1.0)),
            "merge": merge,
            "headway": headway,
            "lane_change": -1.0 if action in (0, 2) else 0.0,
        }

    def _weighted(self, rewards: dict[str, float]) -> float:
        weights = self.config["reward_weights"]
        return float(sum(weights[name] * value for name, value in rewards.items()))

    def _reward(self, action) -> float:
        return self._weighted(self._rewards(action))

    def headway_distance(self) -> float:
        """Bumper-to-bumper gap to the leader in the ego's lane, in [HEADWAY_FLOOR, headway_cap] [m]."""
        ego, cap = self.vehicle, self.config["headway_cap"]
        front, _ = self.road.neighbour_vehicles(ego, ego.lane_index)
        if front is None:
            return cap
        gap = ego.lane_distance_to(front) - (ego.LENGTH + front.LENGTH) / 2
        return float(np.clip(gap, HEADWAY_FLOOR, cap))

    # -------------------------------------------------------------- episode end
    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed or self.succeeded())

    def _is_truncated(self) -> bool:
        return self.policy_steps >= self.config["max_steps"]

    def succeeded(self) -> bool:
        """Past the finish line, with no collision under way (or at the very end of the road)."""
        c, ego = self.config, self.vehicle
        if ego.crashed:
            return False
        x = ego.position[0]
        if x <= scenario.merge_end_x(c["segment_lengths"]) + c["success_distance"]:
            return False
        if x >= sum(c["segment_lengths"]) - ego.LENGTH:
            return True
        return not self.collision_under_way()

    def collision_under_way(self) -> bool:
        """Whether a vehicle overlapping the ego laterally is within FINISH_MIN_GAP or `finish_ttc`."""
        ego = self.vehicle
        lateral = [ego.position[1]]
        if ego.target_lane_index != ego.lane_index:  # mid lane change: the target lane counts too
            target = self.road.network.get_lane(ego.target_lane_index)
            lateral.append(target.position(target.local_coordinates(ego.position)[0], 0)[1])
        for other in self.road.vehicles + self.road.objects:
            if other is ego:
                continue
            half_widths = (ego.WIDTH + other.WIDTH) / 2 + LATERAL_MARGIN
            if min(abs(other.position[1] - y) for y in lateral) >= half_widths:
                continue
            dx = other.position[0] - ego.position[0]
            gap = abs(dx) - (ego.LENGTH + other.LENGTH) / 2
            closing = (ego.velocity[0] - other.velocity[0]) * np.sign(dx)
            if gap < FINISH_MIN_GAP or (closing > 0 and gap < closing * self.config["finish_ttc"]):
                return True
        return False

    # ------------------------------------------------------------------- info
    def hdv_collisions(self) -> int:
        """Collisions this episode in which the ego took no part (HDV–HDV or HDV–obstacle)."""
        return sum(1 for a, b in self.road.collision_pairs if self.vehicle not in (a, b))

    def _info(self, obs, action=None, rewards: dict | None = None) -> dict:
        ego = self.vehicle
        lane = scenario.lane_number(ego.lane_index)
        return {
            "speed": float(ego.speed),
            "crashed": bool(ego.crashed),
            "action": action,
            "lane": lane,
            "merged": lane != scenario.RAMP_LANE,
            "x": float(ego.position[0]),
            "success": self.succeeded(),
            "hdv_collisions": self.hdv_collisions(),
            "hdv_count": self.hdv_count,
            "ego_start_lane": self.ego_start_lane,
            "policy_step": self.policy_steps,
            "rewards": rewards if rewards is not None else self._rewards(action),
        }
