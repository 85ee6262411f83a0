"""Training entry point.

    python -m agents.train --algo sacd --shield none|heuristic|optimisation --horizon 7 [--bounds family|nominal]
                           --mode easy|medium|hard --steps N --seed S --out DIR
                           [--workers 2] [--paper-settings] [--init-from CKPT] [--resume]
                           [--eval-every-episodes 50 | --eval-every-steps N]

Writes DIR/config.json (the resolved config, with the seed streams),
DIR/metrics.csv (one row per training episode and per evaluation),
DIR/checkpoint.pt (atomic, every --checkpoint-every steps and at the end) and
DIR/model.pt (the final policy). Uses only the public API of shieldopt.

Speed on a small machine: the envs run in `--workers` processes (2 by
default, one per core here). A SAC-Discrete worker takes `--rollout-steps`
steps per round, sampling its actions from a copy of the actor sent at the
round's start, while the learner runs the round's gradient steps; the periodic
evaluation runs in a process of its own. `--workers 1` keeps the env in the
learner's process and `--eval-inline` evaluates there, as earlier versions did.

Resume: checkpoint.pt holds everything a run needs to go on (weights,
optimisers, random states, the losslessly compressed replay buffer, the step
and episode counters, the evaluations still running), and is small enough to
commit: `--resume` continues from it on any machine. Episodes that were under
way at the checkpoint are dropped (their transitions stay in the buffer), and
each worker resumes with its next episode seed.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

import shieldopt
from shieldopt import seeds as seed_streams
from shieldopt.io import atomic_write_json, atomic_write_text
from shieldopt.policy import actor_layers
from shieldopt.scenario import BOUND_KINDS, DEFAULT_BOUNDS

from agents import checkpoint
from agents.acktr import ACKTR, ACKTRConfig
from agents.evaluation import EVAL_SEED
from agents.policies import SB3_ALGOS, sb3_class
from agents.sacd import NO_TEACHER, PAPER, SACD, ReplayBuffer, SACDConfig
from agents.workers import TEACHERS, EnvSpec, EnvWorkers, Evaluator, SeededEpisodes

ALGOS = ("sacd", "ppo", "a2c", "acktr")
SHIELDS = ("none", "heuristic", "optimisation")
METRIC_FIELDS = ("kind", "step", "episode", "episodes", "return", "length", "avg_speed", "collision_rate",
                 "success_rate", "interventions", "wall_s")


@dataclass(frozen=True)
class TrainConfig:
    algo: str = "sacd"
    shield: str = "optimisation"  # shield during training and evaluation
    horizon: int = 7  # T_n of the shield
    bounds: str = DEFAULT_BOUNDS  # the shield's `drivers` setting: the driver family's box, or the nominal driver
    mode: str = "easy"
    steps: int = 100_000  # env steps, all workers together
    seed: int = 0
    out: str = "runs/sacd"
    init_from: str | None = None  # checkpoint whose weights start this run (curriculum)
    eval_every_episodes: int = 50  # the paper's evaluation interval
    eval_every_steps: int = 0  # > 0: evaluate every this many env steps instead, a fixed number of points per run
    eval_episodes: int = 10  # episodes per evaluation, on fixed seeds
    checkpoint_every: int = 5000  # env steps
    workers: int = 2  # env processes (one per core of the 2-core machine); 1 = the env in this process
    eval_in_worker: bool = True  # evaluate in a process of its own, so that training does not wait
    sacd: SACDConfig = field(default_factory=SACDConfig)
    acktr: ACKTRConfig = field(default_factory=ACKTRConfig)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo {self.algo!r} is not implemented yet; available: {list(ALGOS)}")
        if self.shield not in SHIELDS:
            raise ValueError(f"unknown shield {self.shield!r}; expected one of {list(SHIELDS)}")
        if self.bounds not in BOUND_KINDS:
            raise ValueError(f"unknown --bounds {self.bounds!r}; expected one of {list(BOUND_KINDS)}")
        if self.mode not in shieldopt.MODES:
            raise ValueError(f"unknown mode {self.mode!r}; expected one of {sorted(shieldopt.MODES)}")
        for name in ("horizon", "steps", "eval_every_episodes", "eval_episodes", "checkpoint_every", "workers"):
            if getattr(self, name) <= 0:
                raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if self.seed < 0:
            raise ValueError(f"--seed must be non-negative, got {self.seed}")
        if self.eval_every_steps < 0:
            raise ValueError(f"--eval-every-steps must be non-negative, got {self.eval_every_steps}")
        if self.sacd.teacher and self.sacd.teacher not in TEACHERS:
            raise ValueError(f"--teacher must be one of {', '.join(TEACHERS)}, got {self.sacd.teacher!r}")

    def evaluation_due(self, step: int, episode: int, episode_ended: bool) -> bool:
        """Whether a periodic evaluation is due after env step `step` (training episode `episode`).

        By steps, the last step is left to the final evaluation that every run ends with.
        """
        if self.eval_every_steps:
            return step % self.eval_every_steps == 0 and step < self.steps
        return episode_ended and episode % self.eval_every_episodes == 0

    @property
    def spec(self) -> EnvSpec:
        return EnvSpec(self.mode, self.shield, self.horizon, self.bounds)

    def eval_seeds(self) -> list[int]:
        """The fixed evaluation episodes: the same for every run, so that curves compare."""
        return seed_streams.episode_seeds("eval", self.mode, EVAL_SEED, self.eval_episodes)


def make(cfg: TrainConfig):
    """The env of `cfg` (mode and shield) in this process."""
    return cfg.spec.make()


def _jsonable(cfg: TrainConfig) -> dict:
    return json.loads(json.dumps(asdict(cfg)))


def _csv(rows: list[dict]) -> str:
    """Rows by step; an evaluation (which may finish later in its worker) after the episode that asked for it."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=METRIC_FIELDS)
    writer.writeheader()
    writer.writerows(sorted(rows, key=lambda r: (r["step"], r["kind"] == "eval")))
    return buf.getvalue()


class EpisodeLog:
    """Per-episode training statistics of one worker, appended to the metric rows when an episode ends.

    `clock()` gives the run's training time so far [s], which each row records as `wall_s`.
    """

    def __init__(self, rows: list[dict], clock) -> None:
        self.rows, self.clock = rows, clock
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
                          "interventions": self.interventions, "wall_s": round(self.clock(), 3)})
        self.clear()


def evaluation_row(step: int, episode: int, result: dict) -> dict:
    return {"kind": "eval", "step": step, "episode": episode, "length": "", "wall_s": "", **result}


class Run:
    """What every algorithm's loop shares: the folder, the logs, the evaluator and the checkpoint files."""

    def __init__(self, cfg: TrainConfig, resume: bool) -> None:
        self.cfg, self.out = cfg, Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ckpt_path = self.out / "checkpoint.pt"
        self.state = checkpoint.load(self.ckpt_path) if resume and self.ckpt_path.exists() else None
        self.resumed_at = self.state["step"] if self.state else (0 if resume else None)
        self.step = self.state["step"] if self.state else 0
        self.episode = self.state["episode"] if self.state else 0
        self.rows: list[dict] = self.state["rows"] if self.state else []
        self.evaluator = Evaluator(cfg.spec, cfg.eval_seeds(), background=cfg.eval_in_worker)
        # Training time is counted across resumes: the checkpoint keeps what was spent before.
        self.started = time.perf_counter() - (self.state.get("wall_s", 0.0) if self.state else 0.0)
        self.logs = [EpisodeLog(self.rows, self.elapsed) for _ in range(cfg.workers)]
        # Each training episode that ended in a collision under a shield, with what replays it
        # (agents.crashes); the workers of SAC-Discrete and ACKTR record them, SB3's do not.
        self.records_crashes = cfg.shield != "none" and cfg.algo not in SB3_ALGOS
        self.crashes: list[dict] = list(self.state.get("crashes", [])) if self.state else []
        if self.records_crashes and self.state:  # drop any recorded after the checkpoint, replayed again now
            atomic_write_json(self.out / "crashes.json", self.crashes)
        self.eval_wait_s = 0.0  # time training waited for periodic evaluations: what they stall it by

    def elapsed(self) -> float:
        """Seconds of training so far, earlier sittings of a resumed run included."""
        return time.perf_counter() - self.started

    def initial_weights(self) -> dict | None:
        """The saved model of a resumed run, or the curriculum's starting weights, or None."""
        if self.state:
            return self.state["model"]
        if self.cfg.init_from:
            return checkpoint.load(self.cfg.init_from)["model"]
        return None

    def worker_episodes(self) -> list[int] | None:
        return list(self.state["worker_episodes"]) if self.state and "worker_episodes" in self.state else None

    def write_config(self, extra: dict) -> None:
        cfg = self.cfg
        streams = {"train": {**seed_streams.describe("train", cfg.mode, cfg.seed),
                             "split": f"worker w of {cfg.workers} plays episodes w, w + {cfg.workers}, ..."},
                   "eval": {**seed_streams.describe("eval", cfg.mode, EVAL_SEED), "seeds": cfg.eval_seeds()}}
        atomic_write_json(self.out / "config.json", {**_jsonable(cfg), "resumed_at_step": self.resumed_at,
                                                     "seed_streams": streams, "torch_threads": torch.get_num_threads(),
                                                     **extra})

    def resubmit_pending(self) -> None:
        for p in (self.state or {}).get("pending_evals", []):
            self.evaluator.submit(p["payload"], p["step"], p["episode"])

    def on_transition(self, worker: int, reward: float, done: bool, info: dict, payload) -> None:
        """Log one transition of one worker (self.step already counts it); at an episode's end, maybe evaluate."""
        self.logs[worker].add(reward, info)
        if done:
            self.episode += 1
            self.logs[worker].close(self.step, self.episode, info)
            if "crash_replay" in info:
                self.crashes.append({"step": self.step, "episode": self.episode, "worker": worker,
                                     "mode": self.cfg.mode, **info["crash_replay"]})
                atomic_write_json(self.out / "crashes.json", self.crashes)
        if self.cfg.evaluation_due(self.step, self.episode, done):
            t0 = time.perf_counter()
            self.evaluator.submit(payload(), self.step, self.episode)
            self.eval_wait_s += time.perf_counter() - t0

    def collect_evaluations(self, wait: bool = False) -> None:
        t0 = time.perf_counter()
        for step, episode, result in self.evaluator.poll(wait):
            self.rows.append(evaluation_row(step, episode, result))
        self.eval_wait_s += time.perf_counter() - t0

    def save(self, extra: dict) -> None:
        self.collect_evaluations()
        checkpoint.save(self.ckpt_path, {**extra, "step": self.step, "episode": self.episode, "rows": self.rows,
                                         "pending_evals": self.evaluator.pending(), "wall_s": self.elapsed(),
                                         "crashes": self.crashes})
        atomic_write_text(self.out / "metrics.csv", _csv(self.rows))
        if self.records_crashes:
            atomic_write_json(self.out / "crashes.json", self.crashes)

    def finish(self, payload: dict, extra: dict) -> dict:
        """Wait for the evaluations under way, evaluate the final policy, write the last checkpoint and model.pt."""
        t0, waited = time.perf_counter(), self.eval_wait_s
        self.collect_evaluations(wait=True)
        self.eval_wait_s, drain_s = waited, time.perf_counter() - t0  # the end's wait is not a stall of training
        evaluations = sum(r["kind"] == "eval" for r in self.rows)
        step, episode, final = self.evaluator.evaluate_now(payload, self.step, self.episode)
        self.rows.append(evaluation_row(step, episode, final))
        self.evaluator.close()
        self.save({**payload, **extra})
        checkpoint.save(self.out / "model.pt", payload)
        return {"step": self.step, "episode": self.episode, "final_eval": final,
                "periodic_evaluations": evaluations, "eval_wait_s": self.eval_wait_s, "eval_drain_s": drain_s}


def crossed(before: int, after: int, every: int) -> int:
    """How many multiples of `every` lie in (before, after]: events due when a counter moves on."""
    return after // every - before // every


def _copy_state(module: torch.nn.Module) -> dict:
    """A snapshot of the weights, safe to queue while training changes them."""
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _spaces(cfg: TrainConfig) -> tuple[int, int]:
    """Observation size and number of actions of the env, read from one built here."""
    env = shieldopt.make_env(cfg.mode)
    try:
        return int(np.prod(env.observation_space.shape)), int(env.action_space.n)
    finally:
        env.close()


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True) -> dict:
    """Train `cfg.algo`; returns the step and episode counters and the final evaluation."""
    # One thread: the cores belong to the env workers (or to the env in this process), and the learner's
    # matrices are small. With torch's default of one thread per core, its idle threads spin between
    # operations and, on this shared 2-core machine, took 5-15 times the CPU per env step.
    torch.set_num_threads(1)
    if cfg.algo in SB3_ALGOS:
        return train_sb3(cfg, resume, progress)
    if cfg.algo == "acktr":
        return train_acktr(cfg, resume, progress)
    return train_sacd(cfg, resume, progress)


def _bar(cfg: TrainConfig, initial: int, progress: bool):
    from tqdm import tqdm

    return tqdm(total=cfg.steps, initial=initial, desc=f"train {cfg.algo} {cfg.shield} {cfg.mode}", unit="step",
                disable=None if progress else True)


def train_sacd(cfg: TrainConfig, resume: bool, progress: bool) -> dict:
    run = Run(cfg, resume)
    torch.manual_seed(cfg.seed)
    obs_dim, n_actions = _spaces(cfg)
    model = SACD(obs_dim, n_actions, cfg.sacd)
    buffer = ReplayBuffer(cfg.sacd.buffer_size, obs_dim)
    rng = np.random.default_rng(cfg.seed)
    if (weights := run.initial_weights()) is not None:
        model.load_state_dict(weights)
    if run.state:
        for name in ("q_opt", "pi_opt", "alpha_opt"):
            getattr(model, name).load_state_dict(run.state[name])
        buffer.load_state_dict(run.state["buffer"])
        rng.bit_generator.state = run.state["rng"]
        torch.set_rng_state(run.state["torch_rng"])
    run.write_config({})

    def payload() -> dict:
        return {"algo": "sacd", "obs_dim": obs_dim, "n_actions": n_actions, "config": _jsonable(cfg),
                "model": _copy_state(model)}

    envs = EnvWorkers(cfg.spec, cfg.workers, cfg.seed, run.worker_episodes(), processes=cfg.workers > 1)

    run.resubmit_pending()
    bar = _bar(cfg, run.step, progress)
    s = cfg.sacd
    try:
        obs = envs.reset().reshape(cfg.workers, -1)
        version, sent = 0, [-1] * cfg.workers  # the actor's version: updates so far, and each worker's copy
        while run.step < cfg.steps:
            # A round: each worker takes up to rollout_steps steps, the last round fewer.
            left = cfg.steps - run.step
            steps = [max(0, min(s.rollout_steps, left - w * s.rollout_steps)) for w in range(cfg.workers)]
            uniform = run.step < s.start_steps  # the uniform warm-up ends at a round's end
            stale = [w for w in range(cfg.workers) if sent[w] != version and not uniform]
            actor = actor_layers(model.state_dict()) if stale else None  # only to the workers whose copy is old
            layers = [actor if w in stale else None for w in range(cfg.workers)]
            envs.rollout_async(steps, layers, uniform, s.teacher if s.teacher_weight else None)
            sent = [version if layers[w] is not None else sent[w] for w in range(cfg.workers)]
            # The gradient steps due in this round run while the workers simulate it.
            before, after = run.step, run.step + sum(steps)
            if after >= s.start_steps and buffer.size >= s.batch_size:
                for _ in range(crossed(before, after, s.update_every) * s.gradient_steps):
                    model.update(buffer.sample(s.batch_size, rng), s.teacher_weight_at(run.step))
                    version += 1
            rollouts = envs.rollout_wait()
            for i in range(max(steps)):  # interleaved, as the workers stepped
                for w in range(cfg.workers):
                    if i >= len(rollouts[w]):
                        continue
                    proposed, st = rollouts[w][i]
                    executed = st.info["shield"]["executed"] if "shield" in st.info else proposed  # Alg. 1, l. 19
                    teacher = st.info.get("teacher", NO_TEACHER)
                    buffer.add(obs[w], executed, st.reward, st.obs.reshape(-1), st.terminated, teacher)
                    if s.intervention_penalty and executed != proposed:  # the proposal, penalised
                        buffer.add(obs[w], proposed, st.reward - s.intervention_penalty, st.obs.reshape(-1),
                                   st.terminated, teacher)
                    run.step += 1
                    run.on_transition(w, st.reward, st.terminated or st.truncated, st.info, payload)
                    obs[w] = (st.reset_obs if st.reset_obs is not None else st.obs).reshape(-1)
            if crossed(before, after, s.target_update_every):
                model.hard_update()
            bar.update(after - before)
            run.collect_evaluations()
            if crossed(before, after, cfg.checkpoint_every):
                run.save({**payload(), **_sacd_extra(model, buffer, rng, envs)})
        bar.close()
        return run.finish(payload(), _sacd_extra(model, buffer, rng, envs))
    finally:
        envs.close()
        run.evaluator.close()


def _sacd_extra(model: SACD, buffer: ReplayBuffer, rng: np.random.Generator, envs: EnvWorkers) -> dict:
    return {"q_opt": model.q_opt.state_dict(), "pi_opt": model.pi_opt.state_dict(),
            "alpha_opt": model.alpha_opt.state_dict(), "buffer": buffer.state_dict(),
            "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "worker_episodes": envs.episodes()}


@dataclass(frozen=True)
class _SB3Env:
    """Picklable thunk for SB3's SubprocVecEnv: env, shield and seed stream built in the worker."""

    spec: EnvSpec
    seed: int
    worker: int
    workers: int
    episode: int

    def __call__(self):
        return SeededEpisodes(self.spec.make(), "train", self.spec.mode, self.seed, self.worker, self.workers,
                              self.episode, ignore_given_seeds=True)


def _ppo_kwargs(cfg: TrainConfig) -> dict:
    """PPO keeps SB3's rollout of 2048 transitions in all (split over the workers) and minibatches of 64."""
    if cfg.algo != "ppo":
        return {}
    per_env = max(1, min(2048, cfg.steps) // cfg.workers)
    return {"n_steps": per_env, "batch_size": min(64, per_env * cfg.workers)}


def train_sb3(cfg: TrainConfig, resume: bool, progress: bool) -> dict:
    """PPO or A2C from Stable-Baselines3 on `cfg.workers` envs (SubprocVecEnv), with the same logs."""
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    run = Run(cfg, resume)
    episodes = run.worker_episodes() or [0] * cfg.workers
    if len(episodes) != cfg.workers:
        raise ValueError(f"the checkpoint has {len(episodes)} workers' episode counters, not {cfg.workers}: "
                         f"resume with --workers {len(episodes)}")
    thunks = [_SB3Env(cfg.spec, cfg.seed, w, cfg.workers, episodes[w]) for w in range(cfg.workers)]
    # Forked like agents.workers' env workers: they never call torch, and start without re-importing.
    method = "fork" if sys.platform == "linux" else "spawn"
    env = SubprocVecEnv(thunks, start_method=method) if cfg.workers > 1 else DummyVecEnv(thunks)
    cls = sb3_class(cfg.algo)
    try:
        if run.state:
            model = cls.load(io.BytesIO(run.state["sb3_zip"]), env=env, device="cpu")
            model.num_timesteps = run.step
        else:
            model = cls("MlpPolicy", env, seed=cfg.seed, device="cpu", verbose=0, **_ppo_kwargs(cfg))
            if cfg.init_from:
                model.set_parameters(io.BytesIO(checkpoint.load(cfg.init_from)["sb3_zip"]), device="cpu")
        run.write_config({"sb3_kwargs": _ppo_kwargs(cfg)})

        def payload() -> dict:
            buf = io.BytesIO()
            model.save(buf)
            return {"algo": cfg.algo, "config": _jsonable(cfg), "sb3_zip": buf.getvalue()}

        def save() -> None:
            run.save({**payload(), "worker_episodes": env.get_attr("episode")})

        class Logger(BaseCallback):
            def _on_step(self) -> bool:
                before = run.step
                for w, (info, done, reward) in enumerate(zip(self.locals["infos"], self.locals["dones"],
                                                             self.locals["rewards"])):
                    run.step += 1
                    run.on_transition(w, float(reward), bool(done), info, payload)
                run.collect_evaluations()
                if crossed(before, run.step, cfg.checkpoint_every):
                    save()
                return run.step < cfg.steps

        run.resubmit_pending()
        if run.step < cfg.steps:
            model.learn(total_timesteps=cfg.steps - run.step, reset_num_timesteps=False, callback=Logger(),
                        progress_bar=False)
        return run.finish(payload(), {"worker_episodes": env.get_attr("episode")})
    finally:
        env.close()
        run.evaluator.close()


def train_acktr(cfg: TrainConfig, resume: bool, progress: bool) -> dict:
    """ACKTR on rollouts of n_steps per worker: one K-FAC step per round of all workers."""
    run = Run(cfg, resume)
    torch.manual_seed(cfg.seed)
    obs_dim, n_actions = _spaces(cfg)
    model = ACKTR(obs_dim, n_actions, cfg.acktr)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    if (weights := run.initial_weights()) is not None:
        model.load_state_dict(weights)
    if run.state:
        model.kfac.load_state_dict(run.state["kfac"])
        rng.bit_generator.state = run.state["rng"]
        gen.set_state(run.state["torch_gen"])
    run.write_config({})

    def payload() -> dict:
        return {"algo": "acktr", "obs_dim": obs_dim, "n_actions": n_actions, "config": _jsonable(cfg),
                "model": _copy_state(model)}

    n = cfg.workers
    envs = EnvWorkers(cfg.spec, n, cfg.seed, run.worker_episodes(), processes=n > 1)

    def extra() -> dict:
        return {"kfac": model.kfac.state_dict(), "rng": rng.bit_generator.state, "torch_gen": gen.get_state(),
                "worker_episodes": envs.episodes()}

    run.resubmit_pending()
    bar = _bar(cfg, run.step, progress)
    try:
        obs = envs.reset().reshape(n, -1)
        while run.step < cfg.steps:  # every round steps all workers: the total rounds up to a multiple of n
            before = run.step
            batch = {"obs": [], "actions": [], "rewards": [], "dones": []}
            for _ in range(min(cfg.acktr.n_steps, -(-(cfg.steps - run.step) // n))):
                actions = model.act_batch(obs, rng)
                envs.step_async(actions)
                steps = envs.step_wait()
                batch["obs"].append(obs.copy())
                batch["actions"].append([st.info["shield"]["executed"] if "shield" in st.info else int(a)
                                         for st, a in zip(steps, actions)])
                rewards, dones = [], []
                for w, st in enumerate(steps):
                    reward = st.reward
                    if st.truncated and not st.terminated:  # a cut episode: bootstrap from its last state
                        reward += cfg.acktr.gamma * float(model.value(st.obs.reshape(-1)))
                    rewards.append(reward)
                    dones.append(float(st.terminated or st.truncated))
                    run.step += 1
                    run.on_transition(w, st.reward, st.terminated or st.truncated, st.info, payload)
                    obs[w] = (st.reset_obs if st.reset_obs is not None else st.obs).reshape(-1)
                batch["rewards"].append(rewards)
                batch["dones"].append(dones)
            last = model.values(obs) * (1.0 - np.asarray(batch["dones"][-1], np.float32))
            model.update(np.stack(batch["obs"]), np.array(batch["actions"]), np.array(batch["rewards"], np.float32),
                         np.array(batch["dones"], np.float32), last, gen)
            bar.update(run.step - before)
            run.collect_evaluations()
            if crossed(before, run.step, cfg.checkpoint_every):
                run.save({**payload(), **extra()})
        bar.close()
        return run.finish(payload(), extra())
    finally:
        envs.close()
        run.evaluator.close()


def build_parser() -> argparse.ArgumentParser:
    class Parser(argparse.ArgumentParser):
        def error(self, message):
            self.exit(2, f"agents.train: error: {message}\n")

    p = Parser(prog="python -m agents.train", description=__doc__.splitlines()[0])
    p.add_argument("--algo", default="sacd", help="sacd | ppo | a2c | acktr")
    p.add_argument("--shield", default="optimisation", help="none | heuristic | optimisation")
    p.add_argument("--horizon", type=int, default=7, help="shield horizon T_n")
    p.add_argument("--bounds", default=DEFAULT_BOUNDS, help=f"whom the shield's certificates hold for: {' | '.join(BOUND_KINDS)}")
    p.add_argument("--mode", default="easy", help="easy | medium | hard")
    p.add_argument("--steps", type=int, default=100_000, help="env steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--init-from", help="checkpoint to start from (curriculum)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--workers", type=int, default=TrainConfig.workers,
                   help="env processes (default 2, one per core); 1 steps the env in this process")
    p.add_argument("--eval-inline", action="store_true", help="evaluate in this process, pausing training")
    p.add_argument("--eval-every-episodes", type=int, default=50)
    p.add_argument("--eval-every-steps", type=int, default=0,
                   help="evaluate every N env steps instead of every --eval-every-episodes episodes (0: off)")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--checkpoint-every", type=int, default=5000)
    p.add_argument("--paper-settings", action="store_true",
                   help="SAC-Discrete as in the paper's Table II (today's defaults too), before the flags below")
    p.add_argument("--batch-size", type=int, help=f"SAC-Discrete minibatch (default {SACDConfig.batch_size})")
    p.add_argument("--update-every", type=int, help=f"env steps between updates (default {SACDConfig.update_every})")
    p.add_argument("--gradient-steps", type=int, help=f"gradient steps per update (default {SACDConfig.gradient_steps})")
    p.add_argument("--start-steps", type=int, help=f"uniform-random steps first (default {SACDConfig.start_steps})")
    p.add_argument("--gamma", type=float, help=f"SAC-Discrete discount (default {SACDConfig.gamma})")
    p.add_argument("--target-update-every", type=int,
                   help=f"env steps between hard target updates (default {SACDConfig.target_update_every})")
    p.add_argument("--rollout-steps", type=int,
                   help=f"env steps per worker per round, acting with the round's actor (default {SACDConfig.rollout_steps})")
    p.add_argument("--target-entropy-ratio", type=float, default=SACDConfig.target_entropy_ratio)
    p.add_argument("--intervention-penalty", type=float, default=SACDConfig.intervention_penalty,
                   help="also store each replaced proposal, its reward less this (default 0: the paper's)")
    p.add_argument("--teacher", default=SACDConfig.teacher,
                   help="kickstarting: a driver whose action in each state the policy also imitates (rule)")
    p.add_argument("--teacher-weight", type=float, default=SACDConfig.teacher_weight,
                   help="weight of the teacher's cross-entropy in the policy loss (default 0: no teacher)")
    p.add_argument("--teacher-decay-steps", type=int, default=SACDConfig.teacher_decay_steps,
                   help="env steps over which that weight falls linearly to 0 (default 0: constant)")
    return p


def sacd_config(args: argparse.Namespace) -> SACDConfig:
    """The paper's preset or the default, then every knob given on the command line."""
    base = PAPER if args.paper_settings else SACDConfig()
    knobs = {k: getattr(args, k) for k in ("batch_size", "update_every", "gradient_steps", "start_steps",
                                          "target_update_every", "rollout_steps", "gamma")
             if getattr(args, k) is not None}
    return replace(base, target_entropy_ratio=args.target_entropy_ratio,
                   intervention_penalty=args.intervention_penalty, teacher=args.teacher,
                   teacher_weight=args.teacher_weight, teacher_decay_steps=args.teacher_decay_steps, **knobs)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = TrainConfig(algo=args.algo, shield=args.shield, horizon=args.horizon, bounds=args.bounds, mode=args.mode,
                          steps=args.steps, seed=args.seed, out=args.out, init_from=args.init_from,
                          eval_every_episodes=args.eval_every_episodes, eval_every_steps=args.eval_every_steps,
                          eval_episodes=args.eval_episodes,
                          checkpoint_every=args.checkpoint_every, workers=args.workers,
                          eval_in_worker=not args.eval_inline, sacd=sacd_config(args))
        result = train(cfg, resume=args.resume)
    except (ValueError, OSError) as exc:
        print(f"agents.train: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
