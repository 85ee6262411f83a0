"""Scenario facts for notebook (a): geometry, spawn statistics over many resets, and a rendered frame.

    python scripts/scenario_facts.py [--resets 300] [--out results/scenario]

Writes OUT/scenario.json (geometry and, per mode, the HDV-count and ego-start-lane
histograms and the HDV spawn positions) and OUT/frame.png (a hard-mode reset).
"""

from __future__ import annotations

import argparse
import io
import os
import sys
from collections import Counter
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import numpy as np  # noqa: E402

from shieldopt import scenario  # noqa: E402
from shieldopt import make_env  # noqa: E402
from shieldopt.io import atomic_write_bytes, atomic_write_json  # noqa: E402
from shieldopt.provenance import provenance  # noqa: E402


def spawn_statistics(mode: str, resets: int) -> dict:
    env = make_env(mode)
    counts, lanes, xs, speeds = Counter(), Counter(), [], []
    for seed in range(resets):
        env.reset(seed=seed)
        u = env.unwrapped
        counts[u.hdv_count] += 1
        lanes[u.ego_start_lane] += 1
        for v in env.unwrapped.road.vehicles:
            if v is not env.unwrapped.vehicle:
                xs.append(float(v.position[0]))
                speeds.append(float(v.speed))
    env.close()
    return {"resets": resets, "hdv_count": {str(k): counts[k] for k in sorted(counts)},
            "ego_start_lane": {str(k): lanes[k] for k in sorted(lanes)},
            "hdv_x_quantiles": np.quantile(xs, [0, 0.25, 0.5, 0.75, 1]).tolist(),
            "hdv_speed_range": [min(speeds), max(speeds)]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resets", type=int, default=300)
    p.add_argument("--out", type=Path, default=Path("results/scenario"))
    args = p.parse_args(argv)
    geometry = {"segment_lengths_m": list(scenario.SEGMENT_LENGTHS), "lane_width_m": scenario.LANE_WIDTH,
                "ramp_y_m": scenario.RAMP_Y, "ramp_amplitude_m": scenario.RAMP_AMPLITUDE,
                "merge_end_x_m": scenario.merge_end_x(), "modes_hdv_range": scenario.MODES,
                "ego_target_speeds": list(scenario.TARGET_SPEEDS), "actions": scenario.ACTIONS}
    stats = {mode: spawn_statistics(mode, args.resets) for mode in scenario.MODES}
    atomic_write_json(args.out / "scenario.json", {"geometry": geometry, "spawn": stats, "provenance": provenance()})
    env = make_env("hard", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    env.close()
    import imageio.v3 as iio

    buf = io.BytesIO()
    iio.imwrite(buf, frame, extension=".png")
    atomic_write_bytes(args.out / "frame.png", buf.getvalue())
    print(f"wrote {args.out / 'scenario.json'} and {args.out / 'frame.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
