"""Training entry point.

    python -m agents.train --algo sacd --shield none|heuristic|optimisation --horizon 7
                           --mode easy|medium|hard --steps N --seed S --out DIR
                           [--init-from CKPT] [--resume]

Writes DIR/config.json (the resolved config), DIR/metrics.csv (one row per
training episode and per evaluation), DIR/checkpoint.pt (atomic, every
--checkpoint-every steps and at the end; --resume continues from it with the
same step counter) and DIR/model.pt (the final policy). Uses only the public
API of shieldopt.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

import shieldopt
from shieldopt.io import atomic_write_json, atomic_write_text
from shieldopt.shield import Shield
from shieldopt.wrapper import ShieldWrapper

from agents import checkpoint
from agents.acktr import ACKTR, ACKTRConfig
from agents.evaluation import run_episodes
from agents.sacd import SACD, ReplayBuffer, SACDConfig

ALGOS = ("sacd", "ppo", "a2c", "acktr")
SHIELDS = ("none", "heuristic", "optimisation")
METRIC_FIELDS = ("kind", "step", "episode", "episodes", "return", "length", "avg_speed", "collision_rate",
                 "success_rate", "interventions")


@dataclass(frozen=True)
class TrainConfig:
    algo: str = "sacd"
    shield: str = "optimisation"  # shield during training and evaluation
    horizon: int = 7  # T_n of the shield
    mode: str = "easy"
    steps: int = 100_000  # env steps
    seed: int = 0
    out: str = "runs/sacd"
    init_from: str | None = None  # checkpoint whose weights start this run (curriculum)
    eval_every_episodes: int = 50  # the paper's evaluation interval
    eval_episodes: int = 10  # episodes per evaluation, on fixed seeds
    checkpoint_every: int = 5000  # env steps
    sacd: SACDConfig = field(default_factory=SACDConfig)
    acktr: ACKTRConfig = field(default_factory=ACKTRConfig)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo {self.algo!r} is not implemented yet; available: {list(ALGOS)}")
        if self.shield not in SHIELDS:
            raise ValueError(f"unknown shield {self.shield!r}; expected one of {list(SHIELDS)}")
        if self.mode not in shieldopt.MODES:
            raise ValueError(f"unknown mode {self.mode!r}; expected one of {sorted(shieldopt.MODES)}")
        for name in ("horizon", "steps", "eval_every_episodes", "eval_episodes", "checkpoint_every"):
            if getattr(self, name) <= 0:
                raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if self.seed < 0:
            raise ValueError(f"--seed must be non-negative, got {self.seed}")


def make(cfg: TrainConfig):
    env = shieldopt.make_env(cfg.mode)
    if cfg.shield != "none":
        env = ShieldWrapper(env, Shield(cfg.shield, cfg.horizon))
    return env


def evaluate(act, cfg: TrainConfig, n: int, seed_base: int = 10_000_000) -> dict:
    """The deterministic policy `act(obs) -> action` on fixed seeds: return, speed, collision and success."""
    env = make(cfg)
    episodes = run_episodes(act, env, range(seed_base, seed_base + n))
    env.close()
    steps = sum(e["length"] for e in episodes)
    return {"episodes": n, "return": float(np.mean([e["return"] for e in episodes])),
            "avg_speed": sum(e["speed_sum"] for e in episodes) / steps,
            "collision_rate": sum(e["crashed"] for e in episodes) / n,
            "success_rate": sum(e["success"] for e in episodes) / n,
            "interventions": sum(e["interventions"] for e in episodes)}


def _policy_payload(model: SACD, cfg: TrainConfig, obs_dim: int) -> dict:
    return {"algo": cfg.algo, "obs_dim": obs_dim, "n_actions": model.n_actions, "config": _jsonable(cfg),
            "model": model.state_dict()}


def _jsonable(cfg: TrainConfig) -> dict:
    return json.loads(json.dumps(asdict(cfg)))


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=METRIC_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


class EpisodeLog:
    """Per-episode training statistics, appended to the metric rows when an episode ends."""

    def __init__(self, rows: list[dict]) -> None:
        self.rows = rows
        self.clear()

    def clear(self) -> None:
        self.ret, self.length, self.speeds, self.interventions = 0.0, 0, [], 0

    def add(self, reward: float, info: dict) -> None:
        self.ret += float(reward)
        self.length += 1
        self.speeds.append(info["speed"])
        self.interventions += int(info.get("shield", {}).get("intervened", False))

    def close(self, step: int, episode: int, info: dict) -> None:
        self.rows.append({"kind": "train", "step": step, "episode": episode, "episodes": 1, "return": self.ret,
                          "length": self.length, "avg_speed": float(np.mean(self.speeds)),
                          "collision_rate": float(info["crashed"]), "success_rate": float(info["success"]),
                          "interventions": self.interventions})
        self.clear()

    def evaluation(self, step: int, episode: int, result: dict) -> None:
        self.rows.append({"kind": "eval", "step": step, "episode": episode, "length": "", **result})


def _start(cfg: TrainConfig, ckpt_path: Path, resume: bool, model, restore) -> tuple[int, int, list[dict]]:
    """Resume from `ckpt_path` (restore(state) reloads what only this algo keeps), or start from
    `cfg.init_from`'s weights, or fresh; write config.json. Returns (step, episode, rows)."""
    if resume and ckpt_path.exists():
        state = checkpoint.load(ckpt_path)
        model.load_state_dict(state["model"])
        restore(state)
        step, episode, rows = state["step"], state["episode"], state["rows"]
    else:
        step, episode, rows = 0, 0, []
        if cfg.init_from:
            model.load_state_dict(checkpoint.load(cfg.init_from)["model"])
    atomic_write_json(Path(cfg.out) / "config.json", {**_jsonable(cfg), "resumed_at_step": step if resume else None})
    return step, episode, rows


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True) -> dict:
    if cfg.algo in SB3_ALGOS:
        return train_sb3(cfg, resume, progress)
    if cfg.algo == "acktr":
        return train_acktr(cfg, resume, progress)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    env = make(cfg)
    obs_dim = int(np.prod(env.observation_space.shape))
    model = SACD(obs_dim, env.action_space.n, cfg.sacd)
    buffer = ReplayBuffer(cfg.sacd.buffer_size, obs_dim)
    rng = np.random.default_rng(cfg.seed)
    ckpt_path = out / "checkpoint.pt"

    def restore(state: dict) -> None:
        for name in ("q_opt", "pi_opt", "alpha_opt"):
            getattr(model, name).load_state_dict(state[name])
        buffer.load_state_dict(state["buffer"])
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])

    step, episode, rows = _start(cfg, ckpt_path, resume, model, restore)

    def save_checkpoint() -> None:
        checkpoint.save(ckpt_path, {
            **_policy_payload(model, cfg, obs_dim), "q_opt": model.q_opt.state_dict(),
            "pi_opt": model.pi_opt.state_dict(), "alpha_opt": model.alpha_opt.state_dict(),
            "buffer": buffer.state_dict(), "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
            "step": step, "episode": episode, "rows": rows})
        atomic_write_text(out / "metrics.csv", _csv(rows))

    from tqdm import tqdm

    eval_rng = np.random.default_rng(0)

    def greedy(o):
        return model.act(o.ravel(), eval_rng, deterministic=True)

    bar = tqdm(total=cfg.steps, initial=step, desc=f"train {cfg.algo} {cfg.shield} {cfg.mode}", unit="step",
               disable=None if progress else True)
    log = EpisodeLog(rows)
    obs, _ = env.reset(seed=cfg.seed * 1_000_000 + episode)
    while step < cfg.steps:
        if step < cfg.sacd.start_steps:
            action = int(rng.integers(env.action_space.n))
        else:
            action = model.act(obs.ravel(), rng)
        next_obs, reward, terminated, truncated, info = env.step(action)
        executed = info["shield"]["executed"] if "shield" in info else action  # Algorithm 1, line 19
        buffer.add(obs.ravel(), executed, reward, next_obs.ravel(), terminated)
        obs = next_obs
        step += 1
        bar.update(1)
        log.add(reward, info)
        if step >= cfg.sacd.start_steps and step % cfg.sacd.update_every == 0 and buffer.size >= cfg.sacd.batch_size:
            model.update(buffer.sample(cfg.sacd.batch_size, rng))
        if step % cfg.sacd.target_update_every == 0:
            model.hard_update()
        if terminated or truncated:
            episode += 1
            log.close(step, episode, info)
            if episode % cfg.eval_every_episodes == 0:
                log.evaluation(step, episode, evaluate(greedy, cfg, cfg.eval_episodes))
            obs, _ = env.reset(seed=cfg.seed * 1_000_000 + episode)
        if step % cfg.checkpoint_every == 0:
            save_checkpoint()
    bar.close()
    final = evaluate(greedy, cfg, cfg.eval_episodes)
    log.evaluation(step, episode, final)
    save_checkpoint()
    checkpoint.save(out / "model.pt", _policy_payload(model, cfg, obs_dim))
    return {"step": step, "episode": episode, "final_eval": final}


SB3_ALGOS = ("ppo", "a2c")


def sb3_class(algo: str):
    import stable_baselines3

    return {"ppo": stable_baselines3.PPO, "a2c": stable_baselines3.A2C}[algo]


def train_sb3(cfg: TrainConfig, resume: bool, progress: bool) -> dict:
    """PPO or A2C from Stable-Baselines3, through the same env and shield wrapper, with the same logs."""
    from stable_baselines3.common.callbacks import BaseCallback

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    env = make(cfg)
    env.reset(seed=cfg.seed * 1_000_000)
    cls = sb3_class(cfg.algo)
    ckpt_path = out / "checkpoint.pt"
    state = {"step": 0, "episode": 0, "rows": []}
    if resume and ckpt_path.exists():
        saved = checkpoint.load(ckpt_path)
        model = cls.load(io.BytesIO(saved["sb3_zip"]), env=env, device="cpu")
        state = {k: saved[k] for k in state}
        model.num_timesteps = state["step"]
    else:
        kwargs = {"n_steps": min(2048, cfg.steps), "batch_size": min(64, cfg.steps)} if cfg.algo == "ppo" else {}
        model = cls("MlpPolicy", env, seed=cfg.seed, device="cpu", verbose=0, **kwargs)
        if cfg.init_from:
            model.set_parameters(io.BytesIO(checkpoint.load(cfg.init_from)["sb3_zip"]), device="cpu")
    atomic_write_json(out / "config.json", {**_jsonable(cfg), "resumed_at_step": state["step"] if resume else None})

    def greedy(o):
        return int(model.predict(o, deterministic=True)[0])

    def payload() -> dict:
        buf = io.BytesIO()
        model.save(buf)
        return {"algo": cfg.algo, "config": _jsonable(cfg), "sb3_zip": buf.getvalue()}

    def save_checkpoint() -> None:
        checkpoint.save(ckpt_path, {**payload(), **state})
        atomic_write_text(out / "metrics.csv", _csv(state["rows"]))

    log = EpisodeLog(state["rows"])

    class Logger(BaseCallback):
        def _on_step(self) -> bool:
            info, done, reward = self.locals["infos"][0], self.locals["dones"][0], self.locals["rewards"][0]
            state["step"] += 1
            log.add(reward, info)
            if done:
                state["episode"] += 1
                log.close(state["step"], state["episode"], info)
                if state["episode"] % cfg.eval_every_episodes == 0:
                    log.evaluation(state["step"], state["episode"], evaluate(greedy, cfg, cfg.eval_episodes))
            if state["step"] % cfg.checkpoint_every == 0:
                save_checkpoint()
            return True

    remaining = cfg.steps - state["step"]
    if remaining > 0:
        model.learn(total_timesteps=remaining, reset_num_timesteps=False, callback=Logger(),
                    progress_bar=False)
    final = evaluate(greedy, cfg, cfg.eval_episodes)
    log.evaluation(state["step"], state["episode"], final)
    save_checkpoint()
    checkpoint.save(out / "model.pt", payload())
    return {"step": state["step"], "episode": state["episode"], "final_eval": final}


def train_acktr(cfg: TrainConfig, resume: bool, progress: bool) -> dict:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    env = make(cfg)
    obs_dim = int(np.prod(env.observation_space.shape))
    model = ACKTR(obs_dim, env.action_space.n, cfg.acktr)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    ckpt_path = out / "checkpoint.pt"

    def restore(state: dict) -> None:
        model.kfac.load_state_dict(state["kfac"])
        rng.bit_generator.state = state["rng"]
        gen.set_state(state["torch_gen"])

    step, episode, rows = _start(cfg, ckpt_path, resume, model, restore)

    def save_checkpoint() -> None:
        checkpoint.save(ckpt_path, {**_policy_payload(model, cfg, obs_dim), "kfac": model.kfac.state_dict(),
                                    "rng": rng.bit_generator.state,
                                    "torch_gen": gen.get_state(), "step": step, "episode": episode, "rows": rows})
        atomic_write_text(out / "metrics.csv", _csv(rows))

    eval_rng = np.random.default_rng(0)

    def greedy(o):
        return model.act(o.ravel(), eval_rng, deterministic=True)

    log = EpisodeLog(rows)
    obs, _ = env.reset(seed=cfg.seed * 1_000_000 + episode)
    while step < cfg.steps:
        batch = {"obs": [], "actions": [], "rewards": [], "dones": []}
        for _ in range(min(cfg.acktr.n_steps, cfg.steps - step)):
            action = model.act(obs.ravel(), rng)
            next_obs, reward, terminated, truncated, info = env.step(action)
            batch["obs"].append(obs.ravel())
            batch["actions"].append(info["shield"]["executed"] if "shield" in info else action)
            batch["rewards"].append(reward)
            # A truncated episode is cut, not ended: bootstrap from its last state.
            batch["dones"].append(float(terminated))
            step += 1
            log.add(reward, info)
            obs = next_obs
            if terminated or truncated:
                episode += 1
                log.close(step, episode, info)
                if episode % cfg.eval_every_episodes == 0:
                    log.evaluation(step, episode, evaluate(greedy, cfg, cfg.eval_episodes))
                obs, _ = env.reset(seed=cfg.seed * 1_000_000 + episode)
                if truncated:
                    batch["dones"][-1] = 0.0
                break
            if step % cfg.checkpoint_every == 0:
                save_checkpoint()
        last_value = 0.0 if batch["dones"][-1] else model.value(obs.ravel())
        model.update(batch["obs"], batch["actions"], np.array(batch["rewards"], np.float32),
                     np.array(batch["dones"], np.float32), last_value, gen)
        if step % cfg.checkpoint_every == 0:
            save_checkpoint()
    final = evaluate(greedy, cfg, cfg.eval_episodes)
    log.evaluation(step, episode, final)
    save_checkpoint()
    checkpoint.save(out / "model.pt", _policy_payload(model, cfg, obs_dim))
    return {"step": step, "episode": episode, "final_eval": final}


def build_parser() -> argparse.ArgumentParser:
    class Parser(argparse.ArgumentParser):
        def error(self, message):
            self.exit(2, f"agents.train: error: {message}\n")

    p = Parser(prog="python -m agents.train", description=__doc__.splitlines()[0])
    p.add_argument("--algo", default="sacd", help="sacd | ppo | a2c | acktr")
    p.add_argument("--shield", default="optimisation", help="none | heuristic | optimisation")
    p.add_argument("--horizon", type=int, default=7, help="shield horizon T_n")
    p.add_argument("--mode", default="easy", help="easy | medium | hard")
    p.add_argument("--steps", type=int, default=100_000, help="env steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--init-from", help="checkpoint to start from (curriculum)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--eval-every-episodes", type=int, default=50)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--checkpoint-every", type=int, default=5000)
    p.add_argument("--start-steps", type=int, default=SACDConfig.start_steps)
    p.add_argument("--target-entropy-ratio", type=float, default=SACDConfig.target_entropy_ratio)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        sacd = replace(SACDConfig(), start_steps=args.start_steps, target_entropy_ratio=args.target_entropy_ratio)
        cfg = TrainConfig(algo=args.algo, shield=args.shield, horizon=args.horizon, mode=args.mode,
                          steps=args.steps, seed=args.seed, out=args.out, init_from=args.init_from,
                          eval_every_episodes=args.eval_every_episodes, eval_episodes=args.eval_episodes,
                          checkpoint_every=args.checkpoint_every, sacd=sacd)
        result = train(cfg, resume=args.resume)
    except (ValueError, OSError) as exc:
        print(f"agents.train: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
