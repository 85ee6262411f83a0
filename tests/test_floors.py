"""Floor rows: drivers that do not learn, tested on the learned rows' test episodes, read into Table IV."""

import csv
import json

import pytest

from shieldopt import seeds

from agents.evaluation import TEST_SEED
from agents.floors import main
from agents.report import write_report


def test_floor_cells_are_tested_on_the_test_stream_and_read_into_table4(tmp_path, capsys):
    args = ["--root", str(tmp_path), "--episodes", "1", "--drivers", "idle", "faster", "--shields", "none",
            "heuristic", "--modes", "easy"]
    assert main(args) == 0
    idle = json.loads((tmp_path / "floor_idle_none" / "easy" / "test.json").read_text())
    assert (idle["algo"], idle["shield"], idle["horizon"], idle["mode"]) == ("idle", "none", 7, "easy")
    assert idle["test"]["per_episode"][0]["seed"] == seeds.episode_seeds("test", "easy", TEST_SEED, 1)[0]
    assert idle["test"]["seed_stream"]["purpose"] == "test" and idle["provenance"]["git"]
    shielded = json.loads((tmp_path / "floor_faster_heuristic" / "easy" / "test.json").read_text())
    assert shielded["test"]["interventions"] > 0  # always-FASTER is overruled by the shield at some point
    assert idle["test"]["interventions"] == 0
    # A second call finds every cell done and tests nothing.
    before = (tmp_path / "floor_idle_none" / "easy" / "test.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main(args) == 0
    assert "4 of 4 floor cells done; testing 0" in capsys.readouterr().out
    assert (tmp_path / "floor_idle_none" / "easy" / "test.json").stat().st_mtime_ns == before
    write_report(tmp_path, tmp_path / "out")
    rows = {(r["method"], r["mode"]): r for r in csv.DictReader((tmp_path / "out" / "tables" / "table4.csv").open())}
    for label, test in (("always-IDLE, no shield", idle), ("always-FASTER, heuristic shield, T_n=7", shielded)):
        r = rows[(label, "easy")]
        assert int(r["collisions"]) == test["test"]["collisions"]
        assert float(r["avg_speed"]) == pytest.approx(test["test"]["avg_speed"])


@pytest.mark.parametrize("args, message", [(["--episodes", "0"], "must be positive"),
                                           (["--drivers", "random"], "invalid choice")])
def test_bad_arguments_exit_2(tmp_path, args, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--root", str(tmp_path), *args])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_a_corrupt_floor_file_is_a_one_line_error(tmp_path, capsys):
    path = tmp_path / "floor_rule_none" / "hard" / "test.json"
    path.parent.mkdir(parents=True)
    path.write_text("{oops")
    assert main(["--root", str(tmp_path), "--drivers", "rule", "--shields", "none", "--modes", "hard"]) == 2
    err = capsys.readouterr().err
    assert "unreadable" in err and str(path) in err and len(err.strip().splitlines()) == 1
