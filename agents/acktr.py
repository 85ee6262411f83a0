"""ACKTR (Wu et al., 2017): advantage actor-critic whose gradient step is K-FAC's natural gradient.

No maintained PyTorch library provides it, so it lives here. Short n-step
rollouts; the Fisher factors come from a sampled-Fisher loss (actions drawn
from the policy, a unit-variance Gaussian on the value).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from agents.kfac import KFAC
from agents.sacd import mlp


@dataclass(frozen=True)
class ACKTRConfig:
    n_steps: int = 20  # rollout length [env steps]
    gamma: float = 0.99
    lr: float = 0.25  # K-FAC step size before the trust region
    kl_clip: float = 1e-3  # trust region on the step's KL estimate
    damping: float = 1e-2
    value_coef: float = 0.5
    entropy_coef: float = 0.01
    hidden: int = 64


class ACKTR(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, cfg: ACKTRConfig) -> None:
        super().__init__()
        self.cfg, self.n_actions = cfg, n_actions
        self.pi = mlp(obs_dim, n_actions, cfg.hidden)
        self.v = mlp(obs_dim, 1, cfg.hidden)
        self.kfac = KFAC(self, lr=cfg.lr, damping=cfg.damping, kl_clip=cfg.kl_clip)

    @torch.no_grad()
    def act(self, obs: np.ndarray, rng: np.random.Generator, deterministic: bool = False) -> int:
        probs = F.softmax(self.pi(torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1)), -1)[0].numpy()
        probs = probs.astype(np.float64)
        return int(np.argmax(probs)) if deterministic else int(rng.choice(self.n_actions, p=probs / probs.sum()))

    @torch.no_grad()
    def act_batch(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Sampled actions for a batch of observations (one per env worker), in one forward pass."""
        probs = F.softmax(self.pi(torch.as_tensor(obs, dtype=torch.float32).reshape(len(obs), -1)), -1)
        return np.array([rng.choice(self.n_actions, p=p / p.sum()) for p in probs.numpy().astype(np.float64)])

    @torch.no_grad()
    def value(self, obs: np.ndarray) -> float:
        return float(self.v(torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1))[0, 0])

    @torch.no_grad()
    def values(self, obs: np.ndarray) -> np.ndarray:
        """V of a batch of observations."""
        return self.v(torch.as_tensor(obs, dtype=torch.float32).reshape(len(obs), -1))[:, 0].numpy()

    def update(self, obs, actions, rewards, dones, last_value, generator: torch.Generator) -> dict:
        """One ACKTR step on a rollout: arrays over time (T,) or over time and workers (T, n).

        `dones` marks episode ends, after which the return restarts; `last_value`
        (a float, or one per worker) bootstraps the return after the last step.
        """
        cfg = self.cfg
        rewards = np.asarray(rewards, np.float32)
        dones = np.asarray(dones, np.float32)
        returns = np.zeros_like(rewards)
        running = np.asarray(last_value, np.float32) if rewards.ndim > 1 else np.float32(last_value)
        for t in reversed(range(len(rewards))):
            running = rewards[t] + cfg.gamma * running * (1.0 - dones[t])
            returns[t] = running
        returns = returns.reshape(-1)
        obs = np.asarray(obs, np.float32).reshape(len(returns), -1)
        actions = np.asarray(actions).reshape(-1)
        obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        logits = self.pi(obs_t)
        values = self.v(obs_t).squeeze(-1)
        logp = F.log_softmax(logits, -1)
        # Sampled Fisher: log-likelihood of actions drawn from the policy, Gaussian value noise.
        sampled = torch.multinomial(logp.exp().detach(), 1, generator=generator).squeeze(-1)
        noise = torch.randn(values.shape, generator=generator)
        fisher = (-logp.gather(-1, sampled[:, None]).mean()
                  + cfg.value_coef * ((values - (values.detach() + noise)) ** 2).mean())
        self.kfac.accumulate(fisher, self)
        advantages = torch.as_tensor(returns) - values.detach()
        a = torch.as_tensor(np.asarray(actions))
        pg_loss = -(logp.gather(-1, a[:, None]).squeeze(-1) * advantages).mean()
        value_loss = F.mse_loss(values, torch.as_tensor(returns))
        entropy = -(logp.exp() * logp).sum(-1).mean()
        loss = pg_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy
        self.zero_grad()
        loss.backward()
        scale = self.kfac.step()
        return {"pg_loss": float(pg_loss.detach()), "value_loss": float(value_loss.detach()),
                "entropy": float(entropy.detach()), "trust_scale": scale}
