"""SAC-Discrete (Christodoulou 2019), as in the paper's Section II and Algorithm 1.

Twin soft Q networks with hard-updated targets, a softmax policy, and an
automatically tuned temperature whose target entropy is a setting. With a
shield, the replay buffer stores the executed action (Algorithm 1, line 19).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


@dataclass(frozen=True)
class SACDConfig:
    """Hyperparameters: the paper's Table II where it gives them (SPEC §4), the update cost included.

    The update cost is set by three knobs: an update every `update_every` env
    steps (counted over all workers), of `gradient_steps` gradient steps on
    minibatches of `batch_size`. The defaults are the paper's (256 every 4
    steps, one gradient step), since SPEC §4 makes the paper's numbers the
    defaults. On one core an update of 256 costs about 1.5 times one of 128, and
    at the paper's rate the updates take roughly a fifth of the CPU of a
    shielded hard-mode step; they run while the env workers simulate.
    `--batch-size 128` or a larger `--update-every` buys env steps per second
    with less learning per step. `PAPER` pins Table II whatever the defaults.
    """

    batch_size: int = 256  # minibatch [transitions]
    buffer_size: int = 500_000  # replay memory [transitions]
    gamma: float = 0.99  # discount
    start_steps: int = 1000  # uniform-random actions before learning [env steps]
    update_every: int = 4  # env steps between updates, counted over all workers
    gradient_steps: int = 1  # gradient steps per update
    target_update_every: int = 8000  # env steps between hard target updates
    lr: float = 3e-4  # Adam learning rate, all three losses
    hidden: int = 256  # width of the two hidden layers
    target_entropy_ratio: float = 0.5  # target entropy = ratio · ln|A|; 0.98 lets α grow without bound
    # Where the shield replaced the proposed action, also learn from the proposal: the same transition with
    # the proposed action and the reward less this penalty (Alshiekh et al., AAAI 2018, "Safe RL via
    # shielding"). 0, the paper's Algorithm 1, stores the executed action alone.
    intervention_penalty: float = 0.0
    # Env steps each worker takes per round, sampling its actions from its own copy of the actor, sent at the
    # round's start. With an update every 4 steps and 2 workers, a round of 4 holds 2 gradient steps: an action
    # is at most 2 of them behind the learner (1 with rounds of 1 step, the paper's acting). Longer rounds even
    # out the workers' uneven step times, while the learner's updates share the cores. On 2 cores, 4 gave 1.28x
    # the env steps per second of 1, and 8 or 16 no more (benchmarks/bench_training.py, docs/agents.md).
    rollout_steps: int = 4
    # Kickstarting (Schmitt et al., 2018, arXiv 1803.03835): the policy loss also takes the cross-entropy to
    # a teacher's action in each sampled state (agents.workers.TEACHERS, checked by TrainConfig; "" for none), weighted by
    # teacher_weight, falling linearly to 0 over teacher_decay_steps env steps of a stage (0: constant).
    # The teacher only labels states; the learner drives. 0, the paper's Algorithm 1, has no teacher.
    teacher: str = ""
    teacher_weight: float = 0.0
    teacher_decay_steps: int = 0

    def __post_init__(self) -> None:
        for name in ("batch_size", "buffer_size", "update_every", "gradient_steps", "target_update_every", "hidden",
                     "rollout_steps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if self.start_steps < 0:
            raise ValueError(f"--start-steps must be non-negative, got {self.start_steps}")
        if not (self.intervention_penalty >= 0 and math.isfinite(self.intervention_penalty)):
            raise ValueError(f"--intervention-penalty must be a finite number >= 0, got {self.intervention_penalty}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"--gamma must be in (0, 1], got {self.gamma}")
        if not (self.teacher_weight >= 0 and math.isfinite(self.teacher_weight)):
            raise ValueError(f"--teacher-weight must be a finite number >= 0, got {self.teacher_weight}")
        if self.teacher_weight > 0 and not self.teacher:
            raise ValueError("--teacher-weight needs a --teacher")
        if self.teacher_decay_steps < 0:
            raise ValueError(f"--teacher-decay-steps must be non-negative, got {self.teacher_decay_steps}")

    def teacher_weight_at(self, step: int) -> float:
        """The teacher term's weight after `step` env steps of this stage."""
        if not self.teacher_decay_steps:
            return self.teacher_weight
        return self.teacher_weight * max(0.0, 1.0 - step / self.teacher_decay_steps)

    @classmethod
    def from_dict(cls, d: dict) -> "SACDConfig":
        """From a recorded config; keys of older versions are dropped, new ones take their defaults."""
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


# The paper's Table II: batch 256, memory 5e5, γ 0.99, 1000 start steps, one gradient step every 4 env
# steps, a hard target update every 8000 steps.
PAPER = SACDConfig(batch_size=256, buffer_size=500_000, gamma=0.99, start_steps=1000, update_every=4,
                   gradient_steps=1, target_update_every=8000, rollout_steps=1)


NO_TEACHER = -1  # a transition without a teacher's action


def mlp(n_in: int, n_out: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, n_out))


def unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(table, idx) with table[idx] bit-for-bit equal to `rows`, table in order of first appearance.

    Rows are grouped by a 64-bit hash of their bits (a sort of 8-byte keys, much
    faster than np.unique(axis=0) on a replay buffer), then checked against
    their group's first row; a hash collision, never seen in practice, falls
    back to np.unique.
    """
    words = np.ascontiguousarray(rows).view(np.uint32).astype(np.uint64)
    multipliers = (np.arange(words.shape[1], dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)) | np.uint64(1)
    keys = (words * multipliers).sum(axis=1, dtype=np.uint64)
    keys ^= keys >> np.uint64(29)
    order = np.argsort(keys, kind="stable")  # stable: each group starts with its first appearance
    starts = np.flatnonzero(np.r_[True, keys[order][1:] != keys[order][:-1]])
    group = np.cumsum(np.r_[False, keys[order][1:] != keys[order][:-1]])
    first = order[starts]  # first appearance of each group
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    idx = np.empty(len(rows), np.int64)
    idx[order] = rank[group]
    table = rows[np.sort(first)]
    if np.array_equal(table[idx].view(np.uint32), np.ascontiguousarray(rows).view(np.uint32)):
        return table, idx
    unique, first, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return unique[order], rank[inverse.reshape(-1)]


class ReplayBuffer:
    """A ring buffer of (obs, action, reward, next_obs, terminated, teacher) in numpy.

    `teacher` is a teacher's action in obs, or NO_TEACHER where none was recorded (SACDConfig.teacher).
    """

    def __init__(self, capacity: int, obs_dim: int) -> None:
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros(capacity, np.int64)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.teacher = np.full(capacity, NO_TEACHER, np.int64)

    def add(self, obs, action: int, reward: float, next_obs, terminated: bool, teacher: int = NO_TEACHER) -> None:
        i = self.pos
        self.obs[i], self.actions[i], self.rewards[i] = obs, action, reward
        self.next_obs[i], self.terminated[i], self.teacher[i] = next_obs, float(terminated), teacher
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = rng.integers(self.size, size=batch)
        return {"obs": torch.from_numpy(self.obs[idx]), "actions": torch.from_numpy(self.actions[idx]),
                "rewards": torch.from_numpy(self.rewards[idx]), "next_obs": torch.from_numpy(self.next_obs[idx]),
                "terminated": torch.from_numpy(self.terminated[idx]), "teacher": torch.from_numpy(self.teacher[idx])}

    def state_dict(self) -> dict:
        """The filled part, losslessly compressed: {"capacity", "size", "pos", "npz": bytes}.

        Almost every next_obs is the obs of a later transition, so observations
        are stored once, in a table ordered by first appearance, and the two
        columns become indices into it (sent as differences, which compress to
        nearly nothing). With np.savez_compressed this is about 65 bytes per
        transition instead of 216 raw, so a checkpoint of 10^5 transitions is
        small enough to commit and carry to another machine.
        """
        n = self.size
        table, idx = unique_rows(np.concatenate([self.obs[:n], self.next_obs[:n]]))
        obs_idx, next_idx = idx[:n], idx[n:]
        buf = io.BytesIO()
        np.savez_compressed(buf, table=table, obs_step=np.diff(obs_idx, prepend=0),
                            next_offset=next_idx - obs_idx, actions=self.actions[:n].astype(np.uint8),
                            rewards=self.rewards[:n], terminated=self.terminated[:n].astype(np.bool_),
                            teacher=self.teacher[:n].astype(np.int8))
        return {"capacity": self.capacity, "size": n, "pos": self.pos, "npz": buf.getvalue()}

    def load_state_dict(self, d: dict) -> None:
        """Restore from `state_dict()`, or from the uncompressed arrays that older checkpoints stored."""
        n = int(d["size"])
        if n > self.capacity:
            raise ValueError(f"the saved replay buffer holds {n} transitions, more than its capacity {self.capacity}")
        self.size, self.pos = n, int(d["pos"])
        if "npz" in d:
            with np.load(io.BytesIO(d["npz"]), allow_pickle=False) as z:
                obs_idx = np.cumsum(z["obs_step"])
                self.obs[:n], self.next_obs[:n] = z["table"][obs_idx], z["table"][obs_idx + z["next_offset"]]
                self.actions[:n], self.rewards[:n] = z["actions"], z["rewards"]
                self.terminated[:n] = z["terminated"]
                self.teacher[:n] = z["teacher"] if "teacher" in z.files else NO_TEACHER  # older checkpoints: none
            return
        for name in ("obs", "next_obs", "actions", "rewards", "terminated"):
            value = d[name]
            getattr(self, name)[:n] = value.numpy() if hasattr(value, "numpy") else value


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
        # Fused Adam: one kernel per optimiser step, a third of the per-tensor loop's time on one CPU thread.
        self.q_opt = torch.optim.Adam([*self.q1.parameters(), *self.q2.parameters()], lr=cfg.lr, fused=True)
        self.pi_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr, fused=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.lr, fused=True)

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

    def losses(self, batch: dict[str, torch.Tensor], teacher_weight: float = 0.0) -> dict[str, torch.Tensor]:
        """The three objectives: soft Q (with Eq. 1's V), policy (Eq. 3, plus the teacher's cross-entropy
        at `teacher_weight`, SACDConfig.teacher) and temperature (Eq. 2)."""
        alpha = self.log_alpha.exp()
        with torch.no_grad():
            next_probs, next_logp = self.probabilities(batch["next_obs"])
            next_q = torch.min(self.q1_target(batch["next_obs"]), self.q2_target(batch["next_obs"]))
            next_v = (next_probs * (next_q - alpha * next_logp)).sum(-1)  # Eq. (1)
            target = batch["rewards"] + self.cfg.gamma * (1 - batch["terminated"]) * next_v
        a = batch["actions"].unsqueeze(-1)
        q1_all, q2_all = self.q1(batch["obs"]), self.q2(batch["obs"])
        q1, q2 = q1_all.gather(-1, a).squeeze(-1), q2_all.gather(-1, a).squeeze(-1)
        q_loss = 0.5 * (F.mse_loss(q1, target) + F.mse_loss(q2, target))
        probs, logp = self.probabilities(batch["obs"])
        q_min = torch.min(q1_all, q2_all).detach()  # the critics' forward pass, reused without its graph
        pi_loss = (probs * (alpha.detach() * logp - q_min)).sum(-1).mean()  # Eq. (3)
        teacher_ce = torch.zeros(())
        if teacher_weight and "teacher" in batch:  # looked at only with a teacher: no cost per update without one
            labelled = batch["teacher"] != NO_TEACHER
            if bool(labelled.any()):
                teacher_ce = F.nll_loss(logp[labelled], batch["teacher"][labelled])
                pi_loss = pi_loss + teacher_weight * teacher_ce
        alpha_loss = (probs.detach() * (-self.log_alpha.exp() * (logp.detach() + self.target_entropy))).sum(-1).mean()  # Eq. (2)
        entropy = -(probs * logp).sum(-1).mean()
        return {"q": q_loss, "pi": pi_loss, "alpha": alpha_loss, "entropy": entropy.detach(),
                "alpha_value": alpha.detach(), "teacher_ce": teacher_ce.detach()}

    def update(self, batch: dict[str, torch.Tensor], teacher_weight: float = 0.0) -> dict[str, float]:
        """One gradient step of all three losses.

        Each loss reaches only its own parameters (the policy loss sees α and
        the critics detached, the temperature loss the policy detached), so one
        backward pass of their sum gives each optimiser exactly the gradient of
        its own loss, with one pass's overhead instead of three.
        """
        out = self.losses(batch, teacher_weight)
        for opt in (self.q_opt, self.pi_opt, self.alpha_opt):
            opt.zero_grad()
        (out["q"] + out["pi"] + out["alpha"]).backward()
        for opt in (self.q_opt, self.pi_opt, self.alpha_opt):
            opt.step()
        return {k: float(v.detach()) for k, v in out.items()}
