"""Which drivers of SPEC §6.3's family may cut into the ego's own space: MOBIL's safety criterion
judged by highway-env's code, on a straight two-lane road.

    python scripts/family_cut_ins.py [--samples 2000] [--seed 0] [--out results/shield/family_cut_ins.json]

A human driver beside the ego changes into the ego's lane only if MOBIL's safety criterion passes:
the ego, as its new follower, would brake no harder than the driver's LANE_CHANGE_MAX_BRAKING_IMPOSED.
That braking is the driver's own IDM applied to the ego, whose desired gap
s0 + v·T + v·Δv / (2√(a·b)) shrinks as the driver is faster than the ego (Δv < 0). For soft
drivers (small a and b) it reaches 0 at a small speed difference, and then the criterion passes
with the two cars side by side: the driver cuts into the ego's box, whatever the ego does next.

For drivers sampled uniformly from the family (and for highway-env's nominal driver), ego speeds
v_e and speed differences Δ = v_driver − v_e, this reports the share of drivers whose criterion
passes at some centre-to-centre distance d in (0, L) (L the vehicle length: overlapping boxes), and
the smallest such d. The incentive half of MOBIL is left out: a slower leader ahead of the driver
supplies it in traffic. A driver under 1 m/s does not change lanes at all. `tests/test_driver_family.py` checks one such driver with the whole of MOBIL.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shieldopt.io import atomic_write_json, atomic_write_text  # noqa: E402
from shieldopt.provenance import provenance  # noqa: E402
from shieldopt.traffic import DRIVER_FAMILY  # noqa: E402

EGO_SPEEDS = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0)
SPEED_DIFFERENCES = (0.0, 1.0, 2.0, 4.0, 6.0, 10.0)  # the driver faster than the ego by this [m/s]
LENGTH = ControlledVehicle.LENGTH


class Pair:
    """The ego on lane 0 of a straight two-lane road, and a driver on lane 1 beside it."""

    def __init__(self) -> None:
        self.road = Road(network=RoadNetwork.straight_road_network(lanes=2, length=10_000),
                         np_random=np.random.default_rng(0))
        lane0, lane1 = (self.road.network.get_lane(("0", "1", k)) for k in (0, 1))
        self.ego = ControlledVehicle(self.road, lane0.position(1000.0, 0.0), speed=0.0, target_speed=25.0)
        self.driver = IDMVehicle(self.road, lane1.position(1000.0, 0.0), speed=0.0)
        self.nominal = {name: getattr(self.driver, name) for name in DRIVER_FAMILY if name != "target_speed"}
        self.road.vehicles.extend([self.ego, self.driver])

    def criterion_passes(self, v_ego: float, v_driver: float, d: float) -> bool:
        """MOBIL's safety criterion for the driver's change onto the ego's lane with its centre d metres
        ahead of the ego's, as IDMVehicle.mobil judges it."""
        self.ego.speed, self.driver.speed = v_ego, v_driver
        self.driver.position = self.ego.position + np.array([d, 4.0])
        _, new_following = self.road.neighbour_vehicles(self.driver, self.ego.lane_index)
        assert new_following is self.ego
        braking = self.driver.acceleration(ego_vehicle=self.ego, front_vehicle=self.driver)
        return braking >= -self.driver.LANE_CHANGE_MAX_BRAKING_IMPOSED

    def smallest_cut_in(self, v_ego: float, dv: float, params: dict | None) -> float | None:
        """The smallest d in (0, L) at which the criterion passes (to 1 cm), or None; `params` None: nominal.

        The new follower's braking falls as d grows (IDM's (gap/d)² term), so the passing distances
        are an interval reaching up to L, and a bisection finds its lower end."""
        for name, value in (params or self.nominal).items():
            setattr(self.driver, name, value)
        v_driver = v_ego + dv
        if abs(v_driver) < 1:  # change_lane_policy: no change below 1 m/s
            return None
        if not self.criterion_passes(v_ego, v_driver, LENGTH - 0.01):
            return None
        lo, hi = 0.0, LENGTH - 0.01  # fails (or is not a gap) at lo, passes at hi
        while hi - lo > 0.01:
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if self.criterion_passes(v_ego, v_driver, mid) else (mid, hi)
        return hi


def format_table(rows: list[dict], args) -> str:
    """A markdown table: per ego speed and speed difference, the share of the family's drivers that cut
    into the box, with the smallest distance [m] for the family and for the nominal driver."""
    lines = [f"Share of {args.samples} family drivers (seed {args.seed}) whose MOBIL safety criterion passes "
             f"with the boxes overlapping (centres under {LENGTH:g} m apart); in brackets the smallest such "
             "distance [m], family / highway-env's nominal driver (-: none).", "",
             "| ego speed | " + " | ".join(f"driver faster by {dv:g} m/s" for dv in SPEED_DIFFERENCES) + " |",
             "|---" * (len(SPEED_DIFFERENCES) + 1) + "|"]
    for v_ego in EGO_SPEEDS:
        cells = []
        for r in (r for r in rows if r["ego_speed"] == v_ego):
            fam, nom = r["family_smallest_distance"], r["nominal_smallest_distance"]
            cells.append(f"{r['family_share_cutting_into_the_box']:.1%} ({'-' if fam is None else f'{fam:.1f}'}"
                         f" / {'-' if nom is None else f'{nom:.1f}'})")
        lines.append(f"| {v_ego:g} m/s | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=2000, help="drivers drawn from the family (default 2000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "results/shield/family_cut_ins.json")
    args = parser.parse_args(argv)
    if args.samples <= 0:
        parser.error("--samples must be positive")
    rng = np.random.default_rng(args.seed)
    drivers = [{name: float(rng.uniform(lo, hi)) for name, (lo, hi) in DRIVER_FAMILY.items()}
               for _ in range(args.samples)]
    pair = Pair()
    rows = []
    for v_ego in EGO_SPEEDS:
        for dv in SPEED_DIFFERENCES:
            found = [pair.smallest_cut_in(v_ego, dv, p) for p in drivers]
            hits = [d for d in found if d is not None]
            cutting = [p for p, d in zip(drivers, found) if d is not None]
            nominal = pair.smallest_cut_in(v_ego, dv, None)
            rows.append({"ego_speed": v_ego, "driver_faster_by": dv,
                         "family_share_cutting_into_the_box": len(hits) / len(drivers),
                         "family_smallest_distance": min(hits) if hits else None,
                         "nominal_smallest_distance": nominal,
                         # what sets them apart: their mean parameters, against the family's mid-range
                         "cutting_drivers_mean": ({name: float(np.mean([p[name] for p in cutting]))
                                                   for name in DRIVER_FAMILY} if cutting else None)})
    result = {"vehicle_length": LENGTH, "samples": args.samples, "seed": args.seed,
              "family": {k: list(v) for k, v in DRIVER_FAMILY.items()}, "rows": rows,
              "provenance": provenance()}
    atomic_write_json(args.out, result)
    table = format_table(rows, args)
    print(table)
    md = args.out.with_suffix(".md")
    atomic_write_text(md, "# Family drivers that cut into the ego's box\n\n" + (__doc__.split("\n\n", 2)[2]).strip()
                      + "\n\nCommand: `python scripts/family_cut_ins.py --samples " + str(args.samples)
                      + "` (" + result["provenance"]["git"] + ").\n\n" + table + "\n")
    print(f"wrote {args.out} and {md}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
