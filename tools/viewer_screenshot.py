"""A picture of a run's recording as the Rerun viewer shows it, without a display: the viewer runs headless.

    python tools/viewer_screenshot.py out/room/run.rrd docs/viewer.png [--frame N] [--size 1600]

It needs a Vulkan adapter: a GPU's, or Mesa's software one (Debian/Ubuntu: `apt-get install mesa-vulkan-drivers`),
which renders slowly, so the screenshot is tried a few times. The layout is the one the recording carries
(warpgs.io.viewer.blueprint for a run's). --frame: the frame timeline's time shown (default: the last).
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from tool_runs import run_tool  # noqa: E402

from warpgs.errors import DataError  # noqa: E402

ATTEMPTS = 5  # each waits up to 15 s for the viewer to paint
SETTLE_S = 10.0  # for the data to reach the views and the start-up notices to fade


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording", help="an .rrd file (a run's run.rrd)")
    p.add_argument("picture", help="the PNG to write")
    p.add_argument("--frame", type=int, help="the frame to show (default: the last)")
    p.add_argument("--size", type=int, default=1600, help="longest side of the picture, pixels")
    args = p.parse_args(argv)
    recording = Path(args.recording)
    if not recording.is_file():
        raise DataError(f"{recording}: no such recording")

    from rerun.experimental import ViewerClient

    viewer = ViewerClient.spawn(headless=True, port=_free_port(), hide_welcome_screen=True)
    try:
        viewer.open(str(recording.resolve()))
        while not (state := viewer.get_state()).recordings or state.loading:
            time.sleep(0.5)
        frames = next(t for t in state.recordings[0].timelines if t.name == "frame")
        viewer.set_time("frame", sequence=frames.end if args.frame is None else args.frame, play_state="paused")
        time.sleep(SETTLE_S)
        for attempt in range(ATTEMPTS):
            try:
                png = viewer.take_screenshot(max_size=args.size)
                break
            except TimeoutError:
                print(f"viewer_screenshot: attempt {attempt + 1} timed out", file=sys.stderr)
        else:
            raise DataError(f"{recording}: the viewer painted no picture in {ATTEMPTS} attempts")
    finally:
        viewer.quit()
    Path(args.picture).write_bytes(png)
    print(args.picture)
    return 0


if __name__ == "__main__":
    run_tool(main)
