"""tools/bench_family.py: both methods over random rooms, the summary over seeds and its Markdown table."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))

import bench_family  # noqa: E402
import results  # noqa: E402
import tool_runs  # noqa: E402

from warpgs.errors import ConfigError  # noqa: E402


def test_seed_ranges_parse_and_bad_ones_name_the_option():
    assert bench_family.parse_seeds("0-3") == [0, 1, 2, 3]
    assert bench_family.parse_seeds("1,4,7-9,4") == [1, 4, 7, 8, 9]
    for bad in ("", "a-b", "-2", "3-1"):
        with pytest.raises(ConfigError, match="--seeds"):
            bench_family.parse_seeds(bad)


def _row(seed, acc, comp, measured, tsdf_acc, tsdf_comp, psnr=20.0):
    figures = {"accuracy_cm": acc, "completion_ratio": comp, "measured_ratio": measured, "heldout_psnr": psnr,
               "heldout_lpips": 0.3, "triangles": 1000}
    tsdf = {"accuracy_cm": tsdf_acc, "completion_ratio": tsdf_comp, "measured_ratio": measured}
    return {"seed": seed, "warpgs": bench_family.seed_figures(figures), "tsdf": bench_family.seed_figures(tsdf)}


def test_summary_takes_medians_the_worst_in_the_right_direction_and_counts_seeds_against_the_tsdf():
    rows = [_row(0, 0.5, 0.90, 1.0, 1.0, 0.95, psnr=18.0), _row(1, 0.3, 0.99, 0.99, 1.2, 0.98),
            _row(2, 1.5, 0.80, 0.8, 1.0, 0.70, psnr=25.0)]
    s = bench_family.summarise(rows)
    assert s["median"]["warpgs"]["accuracy_cm"] == 0.5 and s["worst"]["warpgs"]["accuracy_cm"] == 1.5
    assert s["worst"]["warpgs"]["completion_ratio"] == 0.80 and s["worst"]["warpgs"]["heldout_psnr"] == 18.0
    assert s["median"]["warpgs"]["completion_of_measured"] == pytest.approx(1.0)
    assert s["worst"]["warpgs"]["completion_of_measured"] == pytest.approx(0.9)
    assert "triangles" not in s["worst"]["warpgs"] and s["median"]["warpgs"]["triangles"] == 1000
    assert s["seeds_accuracy_better_than_tsdf"] == 2 and s["seeds_completion_at_least_tsdf"] == 2
    assert s["seeds_compared"] == 3 and "heldout_psnr" not in s["median"]["tsdf"]


def test_a_tiny_family_run_writes_both_methods_and_a_table(tmp_path):
    pytest.importorskip("open3d")
    out = tmp_path / "family"
    argv = ["--seeds", "3", "--device", "cpu", "--width", "48", "--frames", "3", "--stride", "8", "--holdout", "3",
            "--iterations", "2", "--out", str(out)]
    assert bench_family.main(argv) == 0
    record = json.loads((out / "family.json").read_text())
    assert record["seeds"] == [3] and record["settings"]["width"] == 48 and record["settings"]["stride"] == 8
    # the command of the process that ran it (under pytest-xdist not bench_family.py's own)
    assert record["commit"] and record["command"] == tool_runs.command_line() and record["device"].startswith("cpu")
    (seed,) = record["per_seed"]
    assert seed["frames"] == 2 and seed["view"] and seed["objects"]
    for method in ("warpgs", "tsdf"):
        bench = json.loads((out / "seed_3" / method / "bench.json").read_text())
        assert bench["scene"] == "random_3" and bench["settings"]["frames"] == 2
        assert seed[method]["completion_ratio"] == bench["completion_ratio"]
        assert record["median"][method]["accuracy_cm"] == bench["accuracy_cm"]
    assert 0 < seed["warpgs"]["completion_of_measured"] <= 1.01
    table = results.family_tables(record)
    assert table.count("\n| 3 | ") == 1 and "| **median** |" in table and "| **worst** |" in table
    assert record["command"] in table
    noted = results.family_tables({**record, "note": "seed 3 also ran elsewhere"})
    assert noted.rstrip().endswith("`; seed 3 also ran elsewhere")  # what the command alone does not say
    # --resume takes the records already there: nothing runs again, the summary is the same
    written = {m: (out / "seed_3" / m / "bench.json").stat().st_mtime_ns for m in ("warpgs", "tsdf")}
    assert bench_family.main([*argv, "--resume"]) == 0
    assert {m: (out / "seed_3" / m / "bench.json").stat().st_mtime_ns for m in written} == written
    again = json.loads((out / "family.json").read_text())
    assert again["per_seed"] == record["per_seed"] and again["median"] == record["median"]
