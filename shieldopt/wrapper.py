"""`ShieldWrapper`: shields every step of a merging env; SB3 agents use it unchanged."""

from __future__ import annotations

import gymnasium

from shieldopt.shield import Shield


class ShieldWrapper(gymnasium.Wrapper):
    """Replaces each proposed action by the shield's decision; the certificate goes in info["shield"].

    The executed action (not the proposed one) is what the env steps with, so
    rewards and replay buffers see what actually ran (the paper's Algorithm 1).
    """

    def __init__(self, env: gymnasium.Env, shield: Shield, on_decision=None) -> None:
        """`on_decision(env, decision)`, optional, runs after each decision and before the step."""
        super().__init__(env)
        self.shield = shield
        self.on_decision = on_decision
        self.last_decision = None

    def reset(self, **kwargs):
        self.shield.reset()  # a new episode: the shield forgets the plan it remembered
        self.last_decision = None
        return self.env.reset(**kwargs)

    def step(self, action):
        decision = self.shield.certify_action(self.env, action)
        if self.on_decision is not None:
            self.on_decision(self.env, decision)
        ego = self.env.unwrapped.vehicle
        ego.set_override(decision.correction, decision.braking)
        try:
            obs, reward, terminated, truncated, info = self.env.step(decision.action)
        finally:
            ego.clear_override()
        self.last_decision = decision
        info["shield"] = decision.certificate.to_dict()
        return obs, reward, terminated, truncated, info
