"""`shieldopt demo`: render one episode to a GIF, headless, showing the shield at work.

By default the shipped Safe SACD agent drives under the optimisation shield. Each
frame is the state at a decision, before it is executed, with every candidate
action's predicted ego roll-out over the horizon drawn from the shield's own
predictor (`Predictor.predict` at the candidate's correction): the executed one
thick, certified alternatives green, uncertified ones red, candidates the shield
did not need to evaluate grey; outlines mark where the executed roll-out puts the
ego and its modelled neighbours at the horizon's end. The strip below gives the
proposed and executed actions and the certified margin; a red border marks a
decision the shield changed, and a red cross on the road stays where it did. Any policy of `shieldopt verify` can drive (`rule` is the built-in
rule-based driver), with or without a shield.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shieldopt.io import atomic_write_bytes
from shieldopt.scenario import ACTIONS

DRIVER_NAMES = {"safe-sacd": "Safe SACD", "rule": "rule-based driver"}
RENDER_SCALING = 5.0  # [px/m]
STRIP = 40  # height of the text strip under the road [px]
EXECUTED, CERTIFIED, UNCERTIFIED, SKIPPED = (255, 215, 0), (90, 230, 90), (240, 60, 60), (215, 215, 215)
INTERVENTION = (240, 30, 30)
NEIGHBOUR = (100, 200, 255)  # highway-env's colour for the other vehicles


Rollout = tuple[int, np.ndarray, tuple[int, int, int]]  # (action, (2, M+1) ego x, y [m], colour)
Ghost = tuple[float, float, float, tuple[int, int, int]]  # a vehicle's predicted pose at the horizon: x, y, heading, colour


@dataclass
class Frame:
    """What one decision frame shows."""

    step: int
    rollouts: list[Rollout]
    ghosts: list[Ghost]  # the ego and its modelled neighbours at the end of the executed roll-out
    executed: int | None
    proposed: int | None
    margin: float | None
    certified: bool
    outcome: str  # the certificate's: "certified", "backup", "dead_end" or "uncertified"
    intervened: bool
    braking: float | None
    correction: float


def candidate_rollouts(shield, env, decision) -> tuple[list[Rollout], list[Ghost]]:
    """Every action's predicted ego path (x, y) from the current state, as the shield predicts it,
    and where the executed roll-out puts the ego and its modelled neighbours at the horizon.

    The shield's Decision carries each evaluated candidate's correction, not its roll-out,
    so the roll-outs are made again through the shield's predictor at those corrections
    (the executed one at the certificate's plan, which may be a backup plan, or at the
    braking plan of a fallback that brakes at a_min). Actions the shield did not
    evaluate (it stops at a certified proposal) are drawn at u = 0.
    """
    from shieldopt.model import braking_plan
    from shieldopt.predictor import StateError

    try:
        snap = shield.predictor.snapshot(env)
    except StateError:
        return [], []
    cert = decision.certificate
    results = {c.action: c for c in cert.candidates}
    horizon = shield.settings.horizon
    actions = list(ACTIONS)
    u = np.zeros((horizon, len(actions)))
    for a in actions:
        if a in results and len(results[a].correction) == horizon:
            u[:, a] = results[a].correction
    if decision.braking is not None:  # the fallback brakes at a_min whatever its correction says
        u[:, cert.executed] = braking_plan(float(snap.z0[3]), snap.ego_targets[cert.executed][0],
                                           decision.braking, shield.predictor.spec)
    elif len(cert.correction) == horizon:  # the executed plan's own, a backup plan's included
        u[:, cert.executed] = cert.correction
    preds = shield.predictor.predict(snap, actions, u)
    rollouts = []
    for a, pred in zip(actions, preds):
        colour = SKIPPED if a not in results else CERTIFIED if results[a].certified else UNCERTIFIED
        rollouts.append((a, np.asarray(pred.traj[0, :2, :]), EXECUTED if a == cert.executed else colour))
    end = preds[cert.executed].traj[:, :3, -1]  # x, y, heading of the ego, then of each neighbour
    moving = preds[cert.executed].moving
    ghosts = [(*end[0], EXECUTED)] + [(*end[j + 1], NEIGHBOUR) for j in range(len(end) - 1)
                                      if moving is not None and moving[j]]
    return rollouts, ghosts


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one bitmap size only
        return ImageFont.load_default()


def draw_frame(image: np.ndarray, surface, frame: Frame | None, marks: list[tuple[float, float]],
               header: str) -> np.ndarray:
    """The rendered road `image` with the roll-outs, intervention marks and the text strip drawn on."""
    from PIL import Image, ImageDraw

    from shieldopt.model import VEHICLE_LENGTH, VEHICLE_WIDTH

    half_l, half_w = VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2
    h, w = image.shape[:2]
    canvas = Image.new("RGB", (w, h + STRIP), (25, 25, 25))
    canvas.paste(Image.fromarray(image), (0, 0))
    draw = ImageDraw.Draw(canvas)
    small, big = _font(11), _font(13)
    for x, y in marks:
        px, py = surface.pos2pix(x, y)
        if -10 < px < w + 10 and -10 < py < h + 10:
            draw.line([(px - 4, py - 4), (px + 4, py + 4)], fill=INTERVENTION, width=2)
            draw.line([(px - 4, py + 4), (px + 4, py - 4)], fill=INTERVENTION, width=2)
    if frame is not None:
        # The executed roll-out last, so that it lies on top of the ones it shares a path with.
        for action, path, colour in sorted(frame.rollouts, key=lambda r: r[2] == EXECUTED):
            pts = [surface.pos2pix(x, y) for x, y in path.T]
            executed = colour == EXECUTED
            draw.line(pts, fill=colour, width=4 if executed else 2)
            ex, ey = pts[-1]
            r = 4 if executed else 3
            draw.ellipse([ex - r, ey - r, ex + r, ey + r], fill=colour)
        for x, y, heading, colour in frame.ghosts:  # outlines of the predicted poses at the horizon
            cos, sin = np.cos(heading), np.sin(heading)
            corners = [(x + cos * dx - sin * dy, y + sin * dx + cos * dy)
                       for dx, dy in ((half_l, half_w), (half_l, -half_w), (-half_l, -half_w), (-half_l, half_w))]
            draw.polygon([surface.pos2pix(px, py) for px, py in corners], outline=colour, width=1)
        if frame.intervened:
            draw.rectangle([0, 0, w - 1, h - 1], outline=INTERVENTION, width=3)
    draw.text((6, h + 3), header, fill=(235, 235, 235), font=big)
    if frame is not None:
        if frame.executed is None:
            status, colour = "no shield", (235, 235, 235)
        elif frame.certified:
            backup = ", the last plan continued" if frame.outcome == "backup" else ""
            status, colour = f"certified margin {frame.margin:.2f} m{backup}", CERTIFIED
        elif frame.braking is not None:
            status, colour = f"no certificate ({frame.outcome}): braking at {frame.braking:.0f} m/s^2", UNCERTIFIED
        else:
            status, colour = f"no certificate ({frame.outcome})", UNCERTIFIED
        text = status
        if frame.executed is not None:
            text += f"   proposed {ACTIONS[frame.proposed]}, executed {ACTIONS[frame.executed]}"
            if abs(frame.correction) > 1e-9:
                text += f" {frame.correction:+.2f} m/s^2"
        draw.text((6, h + 21), text, fill=colour, font=small)
        if frame.intervened:
            draw.text((w - 330, h + 3), "SHIELD INTERVENED", fill=INTERVENTION, font=big)
        legend = [("executed", EXECUTED), ("certified", CERTIFIED), ("uncertified", UNCERTIFIED),
                  ("not evaluated", SKIPPED)]
        x = w - 330
        for name, c in legend:
            draw.line([(x, h + 28), (x + 14, h + 28)], fill=c, width=3)
            draw.text((x + 18, h + 21), name, fill=c, font=small)
            x += 24 + int(draw.textlength(name, font=small))
    return np.asarray(canvas)


def render_episode(mode: str, seed: int, out: Path, max_steps: int = 300, fps: int = 5,
                   policy: str = "safe-sacd", shield: str = "optimisation", horizon: int = 7) -> dict:
    """Run one episode of `policy` under `shield` ("optimisation", "heuristic" or "none") and write it to `out`."""
    # highway-env disables its viewer under the "dummy" driver; SDL's "offscreen" one needs no screen.
    if os.environ.get("SDL_VIDEODRIVER") in (None, "", "dummy"):
        os.environ["SDL_VIDEODRIVER"] = "offscreen"
    import imageio.v3 as iio

    from shieldopt import make_env
    from shieldopt.verify import SHIELDS, load_policy

    if shield not in SHIELDS:
        raise ValueError(f"unknown shield {shield!r}; expected one of {list(SHIELDS)}")
    drive = load_policy(policy)
    # Closer than the env's default view, so that a horizon's roll-out spans a fair part of the frame.
    env = make_env(mode, seed=seed, render_mode="rgb_array", max_steps=max_steps, scaling=RENDER_SCALING)
    driver = DRIVER_NAMES.get(policy, policy)
    header = f"{driver}, {'no shield' if shield == 'none' else shield + ' shield'}, {mode} mode, seed {seed}"
    frames: list[np.ndarray] = []
    marks: list[tuple[float, float]] = []
    counts = {"decisions": 0, "interventions": 0}

    def snapshot_frame(base_env, frame: Frame | None) -> None:
        image = base_env.render()
        surface = base_env.unwrapped.viewer.sim_surface  # the transform of the image just rendered
        step = "" if frame is None else f", step {frame.step}"
        frames.append(draw_frame(image, surface, frame, marks, header + step))

    if shield != "none":
        from shieldopt.shield import Shield
        from shieldopt.wrapper import ShieldWrapper

        the_shield = Shield(shield, horizon)

        def on_decision(base_env, decision) -> None:
            cert = decision.certificate
            counts["decisions"] += 1
            if cert.intervened:
                counts["interventions"] += 1
                marks.append(tuple(base_env.unwrapped.vehicle.position))
            rollouts, ghosts = candidate_rollouts(the_shield, base_env, decision)
            snapshot_frame(base_env, Frame(
                step=cert.step, rollouts=rollouts, ghosts=ghosts,
                executed=cert.executed, proposed=cert.proposed, margin=cert.margin, certified=cert.certified,
                outcome=getattr(cert, "outcome", "certified" if cert.certified else "uncertified"), intervened=cert.intervened, braking=decision.braking, correction=decision.correction))

        env = ShieldWrapper(env, the_shield, on_decision=on_decision)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset()
    info, done, steps = {}, False, 0
    while not done:
        if not np.isfinite(obs).all():
            raise ValueError(f"the observation at step {steps} has NaN or infinite entries")
        if shield == "none":
            snapshot_frame(env, Frame(step=steps, rollouts=[], ghosts=[], executed=None, proposed=None, margin=None,
                                         certified=False, outcome="unshielded", intervened=False, braking=None,
                                         correction=0.0))
        obs, _, terminated, truncated, info = env.step(drive(env, rng, obs))
        steps += 1
        done = terminated or truncated
    snapshot_frame(env, None)  # the final state
    env.close()
    data = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=int(1000 / fps), loop=0)
    atomic_write_bytes(out, data)
    return {"steps": steps, "frames": len(frames), "crashed": info.get("crashed", False),
            "success": info.get("success", False), "out": str(out), "bytes": len(data), **counts}
