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
