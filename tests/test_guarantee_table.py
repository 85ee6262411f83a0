"""scripts/guarantee_table.py: the headline adds up one revision's runs per mode, drivers, policy and shield."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import guarantee_table  # noqa: E402


def _summary(seed, git, episodes, speed, decisions, violations, rechecked=True, policy="idle"):
    mode = {"episodes": episodes, "collisions": 0, "collisions_by_late_brakers": 0, "avg_speed": speed,
            "success_rate": 1.0, "step_limit_episodes": 0, "decisions": decisions, "interventions": decisions // 2,
            "certified": decisions, "violations": violations, "dead_ends": 1, "dead_end_causes": {"cut_in": 1},
            "mean_length": 70.0}
    return {"modes": {"hard": mode}, "drivers": "nominal", "policy": policy, "shield": "optimisation",
            "bounds": "family-safe", "seed": seed, "rechecked": rechecked, "provenance": {"git": git}}


def test_the_headline_adds_up_the_runs_of_its_revisions_alone(tmp_path):
    runs = {"a": _summary(71, "new", 100, 20.0, 1000, 0), "b": _summary(72, "new", 200, 17.0, 3000, 0, rechecked=False),
            "c": _summary(13, "old", 100, 25.0, 1000, 5)}
    for name, summary in runs.items():
        (tmp_path / "optimisation-family-safe" / name).mkdir(parents=True)
        (tmp_path / "optimisation-family-safe" / name / "summary.json").write_text(json.dumps(summary))
    out = tmp_path / "guarantee.md"
    assert guarantee_table.main(["--dir", str(tmp_path), "--out", str(out), "--headline", "new"]) == 0
    text = out.read_text()
    head = text.split("## The shield as it stands (new)")[1].split("## Totals")[0]
    rows = [line for line in head.splitlines() if line.startswith("| hard")]
    assert len(rows) == 1  # the old revision's run is left out
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    assert cells[4] == "300 (71, 72)"  # episodes, with the seeds
    assert cells[6] == "100"  # only run a was re-checked
    assert cells[7] == "0 / 1000"  # refuted / certified of the re-checked run
    assert cells[8] == "2"  # dead ends of both
    assert cells[11] == "17.75"  # speed weighted by steps: (20·1000 + 17·3000) / 4000
