"""Env workers and the evaluation worker: processes that own an env and its shield.

Each worker builds the env and the ShieldWrapper itself (`EnvSpec.make`), since
the shield holds compiled CasADi functions that are cheaper to build than to
send. On Linux the env workers are forked: they never call torch, so the
learner's torch state cannot hurt them, and they start without importing
anything again (a spawned worker took several seconds more to start here). The
evaluation worker runs torch, so it is spawned, away from the learner's OpenMP
state; it starts in the background and training does not wait for it.

Episode seeds come from `shieldopt.seeds`: worker w of n plays episodes
w, w + n, w + 2n, ... of the run's training stream, so that every episode has
its own seed and each worker's sequence does not depend on the others' timing.
A worker that ends an episode resets at once and returns the new first
observation with the last transition (`Step.reset_obs`).

`EnvWorkers(spec, n, processes=False)` steps the envs in this process: the
single-env path of earlier versions, for debugging and for comparison.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import traceback
from dataclasses import dataclass
from typing import Any, Callable

import gymnasium
import numpy as np

from shieldopt import drivers
from shieldopt import seeds as seed_streams
from shieldopt.policy import MLPPolicy
from shieldopt.scenario import DEFAULT_BOUNDS


@dataclass(frozen=True)
class EnvSpec:
    """What a worker needs to build its env: picklable, unlike the env itself."""

    mode: str
    shield: str = "none"  # none | heuristic | optimisation
    horizon: int = 7
    bounds: str = DEFAULT_BOUNDS  # the shield's `drivers` setting: whom its certificates hold for

    def make(self) -> gymnasium.Env:
        import shieldopt
        from shieldopt.shield import Shield
        from shieldopt.wrapper import ShieldWrapper

        env = shieldopt.make_env(self.mode)
        if self.shield != "none":
            env = ShieldWrapper(env, Shield(self.shield, self.horizon, drivers=self.bounds))
        return env

    def prepare(self) -> None:
        """Build here what every env of this spec shares: the shield's model, compiled and kept per
        process (`shieldopt.model.functions`, about a second of CPU). Workers forked afterwards,
        and envs built here later (the final evaluation), start without building it again."""
        if self.shield == "none":
            return
        env = self.make()
        try:
            env.reset(seed=0)  # a road to bind the model to; the env is thrown away
            env.shield.predictor.bind(env)
        finally:
            env.close()


class SeededEpisodes(gymnasium.Wrapper):
    """Resets every episode with the next seed of worker `worker`'s share of a seed stream."""

    CHUNK = 256  # seeds derived at a time

    def __init__(self, env: gymnasium.Env, purpose: str, mode: str, seed: int, worker: int = 0,
                 workers: int = 1, episode: int = 0, ignore_given_seeds: bool = False) -> None:
        super().__init__(env)
        self.stream = (purpose, mode, seed)
        self.ignore_given_seeds = ignore_given_seeds  # for callers that seed resets their own way (SB3)
        self.worker, self.workers, self.episode = worker, workers, episode
        self.current_seed: int | None = None  # the seed the episode under way was reset with
        self._cache: tuple[int, list[int]] = (0, [])

    def next_seed(self) -> int:
        """The seed of this worker's next episode: stream index episode · workers + worker."""
        index = self.episode * self.workers + self.worker
        start, cached = self._cache
        if not start <= index < start + len(cached):
            start = index
            cached = seed_streams.episode_seeds(*self.stream, count=self.CHUNK * self.workers, start=start)
            self._cache = (start, cached)
        return cached[index - start]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None or self.ignore_given_seeds:
            seed = self.next_seed()
            self.episode += 1
        self.current_seed = seed
        return self.env.reset(seed=seed, options=options)


def slim_info(info: dict) -> dict:
    """The part of an env's info that training logs and stores: cheap to send between processes."""
    shield = info.get("shield")
    out = {"speed": float(info["speed"]), "crashed": bool(info["crashed"]), "success": bool(info["success"])}
    if shield is not None:
        out["shield"] = {"executed": int(shield["executed"]), "intervened": bool(shield["intervened"])}
    return out


@dataclass
class Step:
    """One transition of one worker. After an episode's end, reset_obs is the next episode's first obs."""

    obs: np.ndarray  # the observation the action led to (the terminal one at an episode's end)
    reward: float
    terminated: bool
    truncated: bool
    info: dict
    reset_obs: np.ndarray | None = None


# The stream, beside an episode's seed, of the actions a worker samples in that episode (rollout).
ACTION_STREAM = 7

# Drivers whose action a rollout can record beside each transition, for a learner to imitate (kickstarting).
TEACHERS = {"rule": drivers.rule_based}


class _Local:
    """One env in this process, behind the worker protocol."""

    def __init__(self, spec: EnvSpec, seed: int, worker: int, workers: int, episode: int) -> None:
        self.env = SeededEpisodes(spec.make(), "train", spec.mode, seed, worker, workers, episode)
        self.actions: list[int] = []  # the episode's proposed actions: with its seed, they replay it
        self.record_crashes = spec.shield != "none"  # a shielded run's collision is one to trace
        self.n_actions = int(self.env.action_space.n)
        self.actor: MLPPolicy | None = None
        self.obs: np.ndarray | None = None
        self.rng: np.random.Generator | None = None

    def reset(self) -> np.ndarray:
        self.actions = []
        self.obs = self.env.reset()[0]
        # The actions a rollout samples come from a generator of the episode's own seed: a run is
        # reproducible however its rounds fall, and a resumed one needs no generator state.
        self.rng = np.random.default_rng([self.env.current_seed, ACTION_STREAM])
        return self.obs

    def step(self, action: int) -> Step:
        self.actions.append(int(action))
        obs, reward, terminated, truncated, info = self.env.step(int(action))
        step = Step(obs, float(reward), bool(terminated), bool(truncated), slim_info(info))
        self.obs = obs
        if terminated or truncated:
            if step.info["crashed"] and self.record_crashes:  # env and shield are deterministic: seed and actions replay it
                step.info["crash_replay"] = {"seed": self.env.current_seed, "actions": self.actions}
            step.reset_obs = self.reset()
        return step

    def rollout(self, n: int, layers: list | None, uniform: bool, teacher: str | None = None) -> list[tuple[int, Step]]:
        """n steps with actions this worker samples: uniformly, or from the actor (`layers`, if given,
        replace the one it holds: shieldopt.policy.actor_layers). Returns (proposed action, transition) per step.
        With a `teacher` (a name in TEACHERS), each transition's info["teacher"] is that driver's action
        in the state the step started from; the teacher never drives."""
        if layers is not None:
            self.actor = MLPPolicy(layers)
        if not uniform and self.actor is None:
            raise ValueError("a rollout from the actor before the worker was sent one")
        out = []
        for _ in range(n):
            action = int(self.rng.integers(self.n_actions)) if uniform else self.actor.sample(self.obs, self.rng)
            label = TEACHERS[teacher](self.env, None, self.obs) if teacher else None
            step = self.step(action)
            if label is not None:
                step.info["teacher"] = int(label)
            out.append((action, step))
        return out

    def episode(self) -> int:
        return self.env.episode

    def close(self) -> None:
        self.env.close()


# The learner's ends of the workers' pipes. A forked worker closes its copies, or a pipe would never
# report its learner's death to its worker (the worker itself would still hold the other end open).
_LEARNER_ENDS: list = []


def _serve(conn, build: Callable[[], Any], uses_torch: bool, learner: int) -> None:
    """A worker's loop: call methods of the object `build()` returns, by name, until told to close.

    It also ends when the learner process `learner` is gone, killed or not.
    """
    for end in _LEARNER_ENDS:
        end.close()
    if uses_torch:
        import torch

        torch.set_num_threads(1)  # one core per worker
    try:
        target = build()
        conn.send(("ok", None))
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            while not conn.poll(1.0):
                if os.getppid() != learner:
                    return
            name, args = conn.recv()
        except (EOFError, OSError):
            return
        if name == "close":
            getattr(target, "close", lambda: None)()
            conn.send(("ok", None))
            return
        try:
            conn.send(("ok", getattr(target, name)(*args)))
        except Exception:
            conn.send(("error", traceback.format_exc()))


class WorkerError(RuntimeError):
    """A worker process failed; the message holds its last line."""


_FORKS = sys.platform == "linux"  # processes that do not use torch are forked (_Process)


class _Process:
    """An object built and called in a started process; `call_async` then `result` overlaps work.

    Calls may be sent before the build has finished: the worker answers them
    in order, so nothing waits for a start-up unless it needs the answer.
    """

    def __init__(self, build: Callable[[], Any], uses_torch: bool = False) -> None:
        method = "fork" if _FORKS and not uses_torch else "spawn"
        ctx = mp.get_context(method)
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, build, uses_torch, os.getpid()), daemon=True)
        _LEARNER_ENDS.append(self.conn)
        self.proc.start()
        child.close()
        self.building = True  # the build's answer is still to be read
        self.pending = False  # a call's answer is still to be read

    def _receive(self):
        try:
            status, value = self.conn.recv()
        except EOFError:
            raise WorkerError(f"worker process {self.proc.pid} died (exit code {self.proc.exitcode})") from None
        if status == "error":
            raise WorkerError(f"worker process {self.proc.pid} failed: {value.strip().splitlines()[-1]}")
        return value

    def _built(self) -> None:
        if self.building:
            self.building = False
            self._receive()

    def call_async(self, name: str, *args) -> None:
        if self.pending:
            self.result()
        self.conn.send((name, args))
        self.pending = True

    def ready(self) -> bool:
        """Whether the answer of the call under way has arrived (without waiting for it)."""
        if self.building:
            if not self.conn.poll():
                return False
            self._built()
        return self.pending and self.conn.poll()

    def result(self):
        self._built()
        value = self._receive()
        self.pending = False
        return value

    def call(self, name: str, *args):
        self.call_async(name, *args)
        return self.result()

    def close(self) -> None:
        if self.proc.is_alive():
            try:
                if self.pending or self.building:
                    self.result() if self.pending else self._built()
                self.call("close")
            except (WorkerError, OSError):
                pass
            self.proc.join(timeout=10)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join()
        self.conn.close()
        if self.conn in _LEARNER_ENDS:
            _LEARNER_ENDS.remove(self.conn)


class EnvWorkers:
    """n envs of `spec`, each in its own process (or all in this one), stepped together.

    `step_async(actions)` sends one action to each env and returns at once, so
    the learner can run its gradient steps while the envs simulate;
    `step_wait()` collects the n transitions. `episodes` gives each worker's
    next episode number (0 for a new run, the saved counters on resume).
    """

    def __init__(self, spec: EnvSpec, n: int, seed: int, episodes: list[int] | None = None,
                 processes: bool = True) -> None:
        if n <= 0:
            raise ValueError(f"--workers must be positive, got {n}")
        episodes = episodes or [0] * n
        if len(episodes) != n:
            raise ValueError(f"the checkpoint has {len(episodes)} workers' episode counters, not {n}: "
                             f"resume with --workers {len(episodes)}")
        self.n, self.processes = n, processes
        builds = [_Builder(spec, seed, w, n, episodes[w]) for w in range(n)]
        if processes and _FORKS:
            spec.prepare()  # once here rather than once in every forked worker
        self.workers = [_Process(b) for b in builds] if processes else [b() for b in builds]
        self._actions: list[int] = []
        self._rollout: list = []
        self._uniform, self._teacher = False, None

    def reset(self) -> np.ndarray:
        if self.processes:
            for w in self.workers:
                w.call_async("reset")
            return np.stack([w.result() for w in self.workers])
        return np.stack([w.reset() for w in self.workers])

    def step_async(self, actions) -> None:
        """Send actions[i] to worker i; fewer actions than workers step only the first ones."""
        self._actions = [int(a) for a in actions]
        if self.processes:
            for w, a in zip(self.workers, self._actions):
                w.call_async("step", a)

    def step_wait(self) -> list[Step]:
        """The transitions of the workers stepped by the last step_async, in worker order."""
        stepped = self.workers[:len(self._actions)]
        if self.processes:
            return [w.result() for w in stepped]
        return [w.step(a) for w, a in zip(stepped, self._actions)]

    def rollout_async(self, steps: list[int], layers: list, uniform: bool, teacher: str | None = None) -> None:
        """Worker i takes steps[i] steps (none if 0), sampling its own actions: uniformly, or from its
        copy of the actor, which layers[i] replaces where it is not None (see _Local.rollout)."""
        self._rollout = list(zip(self.workers, steps, layers))
        self._uniform, self._teacher = uniform, teacher
        if self.processes:
            for w, n, lay in self._rollout:
                if n:
                    w.call_async("rollout", n, lay, uniform, teacher)

    def rollout_wait(self) -> list[list[tuple[int, Step]]]:
        """Each worker's (proposed action, transition) pairs of the last rollout_async, in worker order
        (an empty list for a worker that took no steps)."""
        if self.processes:
            return [w.result() if n else [] for w, n, _ in self._rollout]
        return [w.rollout(n, lay, self._uniform, self._teacher) if n else [] for w, n, lay in self._rollout]

    def episodes(self) -> list[int]:
        """Each worker's next episode number: what a checkpoint stores to resume the seed streams."""
        if self.processes:
            return [w.call("episode") for w in self.workers]
        return [w.episode() for w in self.workers]

    def close(self) -> None:
        for w in self.workers:
            w.close()


@dataclass(frozen=True)
class _Builder:
    """Picklable thunk that builds one worker's env in the worker."""

    spec: EnvSpec
    seed: int
    worker: int
    workers: int
    episode: int

    def __call__(self) -> _Local:
        return _Local(self.spec, self.seed, self.worker, self.workers, self.episode)


def run_episodes(act: Callable[[np.ndarray], int], env: gymnasium.Env, seeds,
                 on_step: Callable[[int, dict], None] | None = None) -> list[dict]:
    """One record per episode of `act(obs) -> action` on `env`, reset with each of `seeds`;
    `on_step(action, info)`, if given, sees every step."""
    per_episode = []
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        done, ret, speeds, interventions = False, 0.0, [], 0
        while not done:
            action = act(obs)
            obs, reward, terminated, truncated, info = env.step(action)
            if on_step is not None:
                on_step(action, info)
            ret += float(reward)
            speeds.append(float(info["speed"]))
            interventions += int(info.get("shield", {}).get("intervened", False))
            done = terminated or truncated
        per_episode.append({"seed": int(seed), "return": ret, "length": len(speeds),
                            "avg_speed": float(np.mean(speeds)), "speed_sum": float(np.sum(speeds)),
                            "crashed": bool(info["crashed"]), "success": bool(info["success"]),
                            "interventions": interventions})
    return per_episode


def evaluation_summary(episodes: list[dict]) -> dict:
    """What an in-training evaluation records: mean return, speed over all steps, rates, interventions."""
    n, steps = len(episodes), sum(e["length"] for e in episodes)
    return {"episodes": n, "return": float(np.mean([e["return"] for e in episodes])),
            "avg_speed": sum(e["speed_sum"] for e in episodes) / steps,
            "collision_rate": sum(e["crashed"] for e in episodes) / n,
            "success_rate": sum(e["success"] for e in episodes) / n,
            "interventions": sum(e["interventions"] for e in episodes)}


class _EvalTarget:
    """The evaluation worker's state: its env, and the policies it is sent as payloads."""

    def __init__(self, spec: EnvSpec) -> None:
        self.env = spec.make()

    def evaluate(self, payload: dict, seeds: list[int]) -> dict:
        from agents.policies import policy_from_payload

        policy = policy_from_payload(payload, "evaluation payload")
        rng = np.random.default_rng(0)
        return evaluation_summary(run_episodes(lambda obs: policy(self.env, rng, obs), self.env, seeds))

    def close(self) -> None:
        self.env.close()


@dataclass(frozen=True)
class _EvalBuilder:
    spec: EnvSpec

    def __call__(self) -> _EvalTarget:
        return _EvalTarget(self.spec)


class Evaluator:
    """Periodic evaluation on fixed seeds, in a process of its own so that training never waits for it.

    `submit(payload, step, episode)` queues the greedy policy of a model
    payload; `poll()` returns the finished (step, episode, result) triples in
    order. The result depends only on the payload and the seeds, never on when
    it ran, so the logs are the same as with evaluation inline
    (`background=False`). `pending()` lists what a checkpoint must keep so that
    a resumed run still records every evaluation.
    """

    def __init__(self, spec: EnvSpec, seeds: list[int], background: bool = True) -> None:
        self.spec, self.seeds, self.background = spec, [int(s) for s in seeds], background
        self.queue: list[tuple[int, int, dict]] = []  # submitted, not yet returned; the head is running
        self.done: list[tuple[int, int, dict]] = []
        self._worker: _Process | _EvalTarget | None = None

    def _target(self):
        if self._worker is None:
            builder = _EvalBuilder(self.spec)
            self._worker = _Process(builder, uses_torch=True) if self.background else builder()
        return self._worker

    def submit(self, payload: dict, step: int, episode: int) -> None:
        if not self.background:
            self.done.append((step, episode, self._target().evaluate(payload, self.seeds)))
            return
        self.queue.append((step, episode, payload))
        if len(self.queue) == 1:
            self._target().call_async("evaluate", payload, self.seeds)

    def poll(self, wait: bool = False) -> list[tuple[int, int, dict]]:
        """Finished evaluations, oldest first; with wait=True, after all queued ones have finished."""
        while self.queue and (wait or self._target().ready()):
            step, episode, _ = self.queue.pop(0)
            self.done.append((step, episode, self._target().result()))
            if self.queue:
                self._target().call_async("evaluate", self.queue[0][2], self.seeds)
        done, self.done = self.done, []
        return done

    def evaluate_now(self, payload: dict, step: int, episode: int) -> tuple[int, int, dict]:
        """Evaluate after everything queued, and wait: in the worker if it runs, else here, sparing its start."""
        if self.background and self._worker is None:
            target = _EvalBuilder(self.spec)()
            try:
                return step, episode, target.evaluate(payload, self.seeds)
            finally:
                target.close()
        self.submit(payload, step, episode)
        return self.poll(wait=True)[-1]

    def pending(self) -> list[dict]:
        return [{"step": s, "episode": e, "payload": p} for s, e, p in self.queue]

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()
            self._worker = None


def cpu_count() -> int:
    """Cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1
