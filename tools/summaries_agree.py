"""Do two runs of the same scene agree (a CPU and a GPU run, say)? Compares their summary.json figures within
the tolerances below, prints one line per figure, and exits 1 if any is outside.

    python tools/summaries_agree.py out/room_cpu/summary.json out/room_gpu/summary.json

Floating-point sums run in another order on a GPU (atomic additions), and the optimisation carries the rounding
on, so the maps are not bit-identical; what the user sees must agree to within these tolerances.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

#: figure: (tolerance, relative?) - relative tolerances are a share of the first run's value
TOLERANCES = {
    "surfels": (0.05, True),
    "triangles": (0.05, True),
    "psnr": (0.3, False),  # dB
    "accuracy_cm": (0.01, False),
    "completion_cm": (0.02, False),
    "completion_ratio": (0.001, False),  # within 5 cm
    "completion_ratio_1cm": (0.005, False),
    "accuracy_ratio": (0.001, False),
}


def compare(first: dict, second: dict) -> list[tuple[str, float, float, bool]]:
    """(figure, first value, second value, within tolerance) for each figure both summaries have."""
    rows = []
    for name, (tolerance, relative) in TOLERANCES.items():
        if name in first and name in second:
            a, b = float(first[name]), float(second[name])
            limit = tolerance * abs(a) if relative else tolerance
            rows.append((name, a, b, abs(a - b) <= limit))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("first", type=Path)
    parser.add_argument("second", type=Path)
    args = parser.parse_args(argv)
    summaries = []
    for path in (args.first, args.second):
        try:
            summaries.append(json.loads(path.read_text()))
        except (OSError, ValueError) as err:
            print(f"summaries_agree: {path}: {err}", file=sys.stderr)
            return 2
    rows = compare(*summaries)
    for name, a, b, ok in rows:
        print(f"{name:22s} {a:14.4f} {b:14.4f}  {'agree' if ok else 'DIFFER'}")
    return 0 if rows and all(ok for *_, ok in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
