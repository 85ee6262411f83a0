"""SAC-Discrete (Christodoulou 2019), as in the paper's Section II and Algorithm 1.

Twin soft Q networks with hard-updated targets, a softmax policy, and an
automatically tuned temperature whose target entropy is a setting. With a
shield, the replay buffer stores the executed action (Algorithm 1, line 19).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


@dataclass(frozen=True)
class SACDConfig:
    """Hyperparameters; defaults from the paper's Table II where it gives them."""

    batch_size: int = 256  # minibatch [transitions]
    buffer_size: int = 500_000  # replay memory [transitions]
    gamma: float = 0.99  # discount
    start_steps: int = 1000  # uniform-random actions before learning [env steps]
    update_every: int = 4  # env steps per gradient step
    target_update_every: int = 8000  # env steps between hard target updates
    lr: float = 3e-4  # Adam learning rate, all three losses
    hidden: int = 256  # width of the two hidden layers
    target_entropy_ratio: float = 0.5  # target entropy = ratio · ln|A|; 0.98 lets α grow without bound


def mlp(n_in: int, n_out: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, n_out))


class ReplayBuffer:
    """A ring buffer of (obs, action, reward, next_obs, terminated) in numpy."""

    def __init__(self, capacity: int, obs_dim: int) -> None:
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros(capacity, np.int64)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)

    def add(self, obs, action: int, reward: float, next_obs, terminated: bool) -> None:
        i = self.pos
        self.obs[i], self.actions[i], self.rewards[i] = obs, action, reward
        self.next_obs[i], self.terminated[i] = next_obs, float(terminated)
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = rng.integers(self.size, size=batch)
        return {"obs": torch.from_numpy(self.obs[idx]), "actions": torch.from_numpy(self.actions[idx]),
                "rewards": torch.from_numpy(self.rewards[idx]), "next_obs": torch.from_numpy(self.next_obs[idx]),
                "terminated": torch.from_numpy(self.terminated[idx])}

    def state_dict(self) -> dict:
        n = self.size
        return {"capacity": self.capacity, "size": n, "pos": self.pos, "obs": self.obs[:n].copy(),
                "next_obs": self.next_obs[:n].copy(), "actions": self.actions[:n].copy(),
                "rewards": self.rewards[:n].copy(), "terminated": self.terminated[:n].copy()}

    def load_state_dict(self, d: dict) -> None:
        n = d["size"]
        self.size, self.pos = n, d["pos"]
        for name in ("obs", "next_obs", "actions", "rewards", "terminated"):
            getattr(self, name)[:n] = d[name]


class SACD(nn.Module):
    """Actor, twin critics, their targets and the log-temperature."""

    def __init__(self, obs_dim: int, n_actions: int, cfg: SACDConfig) -> None:
        super().__init__()
        self.cfg, self.n_actions = cfg, n_actions
        self.actor = mlp(obs_dim, n_actions, cfg.hidden)
        self.q1, self.q2 = mlp(obs_dim, n_actions, cfg.hidden), mlp(obs_dim, n_actions, cfg.hidden)
        self.q1_target, self.q2_target = mlp(obs_dim, n_actions, cfg.hidden), mlp(obs_dim, n_actions, cfg.hidden)
        self.hard_update()
        self.log_alpha = nn.Parameter(torch.zeros(()))
        self.target_entropy = cfg.target_entropy_ratio * math.log(n_actions)
        self.q_opt = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=cfg.lr)
        self.pi_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr)

    def hard_update(self) -> None:
        self.q1_target.load_state_dict(self.q1.state_dict())
        self.q2_target.load_state_dict(self.q2.state_dict())

    def probabilities(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self.actor(obs)
        return F.softmax(logits, -1), F.log_softmax(logits, -1)

    @torch.no_grad()
    def act(self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False) -> int:
        probs, _ = self.probabilities(torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1))
        probs = probs[0].numpy().astype(np.float64)
        if deterministic:
            return int(np.argmax(probs))
        return int(rng.choice(self.n_actions, p=probs / probs.sum()))

    def losses(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The three objectives: soft Q (with Eq. 1's V), policy (Eq. 3) and temperature (Eq. 2)."""
        alpha = self.log_alpha.exp()
        with torch.no_grad():
            next_probs, next_logp = self.probabilities(batch["next_obs"])
            next_q = torch.min(self.q1_target(batch["next_obs"]), self.q2_target(batch["next_obs"]))
            next_v = (next_probs * (next_q - alpha * next_logp)).sum(-1)  # Eq. (1)
            target = batch["rewards"] + self.cfg.gamma * (1 - batch["terminated"]) * next_v
        a = batch["actions"].unsqueeze(-1)
        q1 = self.q1(batch["obs"]).gather(-1, a).squeeze(-1)
        q2 = self.q2(batch["obs"]).gather(-1, a).squeeze(-1)
        q_loss = 0.5 * (F.mse_loss(q1, target) + F.mse_loss(q2, target))
        probs, logp = self.probabilities(batch["obs"])
        with torch.no_grad():
            q_min = torch.min(self.q1(batch["obs"]), self.q2(batch["obs"]))
        pi_loss = (probs * (alpha.detach() * logp - q_min)).sum(-1).mean()  # Eq. (3)
        alpha_loss = (probs.detach() * (-self.log_alpha.exp() * (logp.detach() + self.target_entropy))).sum(-1).mean()  # Eq. (2)
        entropy = -(probs * logp).sum(-1).mean()
        return {"q": q_loss, "pi": pi_loss, "alpha": alpha_loss, "entropy": entropy.detach(),
                "alpha_value": alpha.detach()}

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        out = self.losses(batch)
        for opt, loss in ((self.q_opt, out["q"]), (self.pi_opt, out["pi"]), (self.alpha_opt, out["alpha"])):
            opt.zero_grad()
            loss.backward()
            opt.step()
        return {k: float(v.detach()) for k, v in out.items()}
