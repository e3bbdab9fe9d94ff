"""tools/long_scan.py: the per-frame memory record it writes for a short scan, read back."""

import importlib.util
import json
from pathlib import Path

TOOL = Path(__file__).resolve().parents[1] / "tools" / "long_scan.py"


def test_long_scan_writes_a_record_per_frame_and_a_plot(tmp_path):
    spec = importlib.util.spec_from_file_location("long_scan_tool", TOOL)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    assert tool.main(["--frames", "12", "--device", "cpu", "--max-edge", "0.2", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "memory.json").read_text())
    rows, summary = record["per_frame"], record["summary"]
    assert [r["frame"] for r in rows] == list(range(12)) and summary["frames"] == 12
    assert all(r["host_rss_mb"] > 0 and r["surfels"] > 0 and r["device_mb"] is None for r in rows)
    assert summary["final_surfels"] == rows[-1]["surfels"]
    assert summary["peak_host_rss_mb"] == max(r["host_rss_mb"] for r in rows)
    assert (tmp_path / "memory.png").stat().st_size > 1000


def test_long_scan_with_budgets_records_regions_leaving_and_coming_back(tmp_path, capsys):
    """The offloading scan of docs/RESULTS.md for 150 frames (a lap and a quarter): frozen regions leave the device
    once the budget is passed, spill to disk, and come back as the camera returns; the sensor's reach stays within
    the keep radius, so the tool notes nothing."""
    spec = importlib.util.spec_from_file_location("long_scan_tool", TOOL)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    assert tool.main(["--frames", "150", "--scene", "random", "--seed", "37", "--max-depth", "3.0", "--keep-radius",
                      "5.0", "--device-budget-mb", "0.05", "--host-budget-mb", "0.02", "--max-edge", "0.2",
                      "--device", "cpu", "--out", str(tmp_path)]) == 0
    assert "note" not in capsys.readouterr().err
    record = json.loads((tmp_path / "memory.json").read_text())
    rows, summary = record["per_frame"], record["summary"]
    assert summary["reach_m"] < summary["keep_radius"]
    assert max(r["on_disk"] for r in rows) > 0 and rows[-1]["restored"] > 0
    assert all(r["restored"] == r["moved_out"] - r["offloaded"] and r["on_disk"] <= r["offloaded"] for r in rows)
    spilled = sorted((tmp_path / "spill").glob("*.npz"))
    assert summary["spill_files"] == rows[-1]["spill_files"] == len(spilled)
    assert abs(summary["spill_mb"] - sum(p.stat().st_size for p in spilled) / 2**20) < 1e-9
    assert isinstance(summary["rss_slope_kb_per_frame"], float)
