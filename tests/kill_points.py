"""The moments at which the fault-injection tests (tests/test_resume.py) kill the command line with SIGKILL.

Every file a run writes is written under a temporary name and renamed over its final name with os.replace
(warpgs.io.export.temporary_path), so the renames and the start of each frame's mapping are the points where what
is on disk changes or a frame's work begins. A point is keyed by (frame, ordinal): the index of the frame being
mapped (-1 before the first, END while the final outputs are written) and its place among that frame's points, so
a resumed run, which maps the frames after its checkpoint exactly as an uninterrupted run does, meets the same
points under the same keys.

At a rename a kill comes in one of three phases: "during" the write (the temporary file cut to a share of its
bytes, which is what a process killed while writing leaves), "before" the rename (the file complete under its
temporary name) or "after" it.

    python tests/kill_points.py     # serve: one run a request, each in a process of its own

reads one JSON request a line on stdin, {"argv": [...], "log": PATH, "output": PATH, "moment": M or null,
"record": bool}, and runs the command line (`warpgs.run.main(argv)`) in a child forked for it, stdout and stderr
to `output`: with a moment {"frame", "ordinal", "phase", "share"} the child appends every point to `log` and kills
itself with SIGKILL at the first point at or after the moment's key (appended with the phase); with `record` it
appends every point to `log` and runs to its end. It answers each request with one JSON line, {"returncode": ...}
(-9 for a SIGKILL). Forking from a process that has imported and started everything a run needs once keeps each
killed run to the work it does (a fresh interpreter takes seconds to start on a small machine).
"""

from __future__ import annotations

import json
import os
import re
import signal
import sys
from pathlib import Path

PHASES = ("during", "before", "after")
END = 10**9  # the "frame" of the final outputs, after every frame (a run resumed with all frames mapped has none)

# what each renamed file is, by its final name
KINDS = [("layer", r"layers/update_\d+\.usdc$"), ("spill", r"spill/region_[^/]*\.npz$"),
         ("checkpoint", r"checkpoint\.npz$"), ("root", r"scene\.usda$"), ("mesh", r"mesh\.ply$"),
         ("surfels", r"surfels\.ply$"), ("summary", r"summary\.json$")]


def kind_of(path) -> str:
    name = os.fspath(path).replace(os.sep, "/")
    return next((kind for kind, pattern in KINDS if re.search(pattern, name)), "other")


class KillPoints:
    """Hooks for os.replace, Reconstructor.step and RunOutputs.finish that call `at(point, rename, src)` at every
    point: `point` a dict (frame, ordinal, kind: "map" or the renamed file's kind, file), `rename` the rename still
    to do and `src` the temporary file (None at a frame's start). `at` does the rename, or not, and returns."""

    def __init__(self, at):
        self.at, self.frame, self.ordinal = at, -1, 0

    def _point(self, kind: str, file: str | None) -> dict:
        point = {"frame": self.frame, "ordinal": self.ordinal, "kind": kind, "file": file}
        self.ordinal += 1
        return point

    def replace(self, real):
        def replace(src, dst, *args, **kwargs):
            self.at(self._point(kind_of(dst), Path(dst).name), lambda: real(src, dst, *args, **kwargs), src)
        return replace

    def step(self, real):
        def step(rec, frame):
            self.frame, self.ordinal = int(frame.index), 0
            self.at(self._point("map", None), None, None)
            return real(rec, frame)
        return step

    def finish(self, real):
        def finish(outputs):
            self.frame, self.ordinal = END, 0
            return real(outputs)
        return finish


def _append(log: Path, entry: dict) -> None:
    with open(log, "a") as f:  # once written, a SIGKILL does not lose it (the kernel holds it)
        f.write(json.dumps(entry) + "\n")


def recorder(log: Path) -> KillPoints:
    """Hooks that do every rename and append every point to log, for the run never killed."""
    def at(point, rename, src):
        _append(log, point)
        if rename is not None:
            rename()
    return KillPoints(at)


def killer(moment: dict, log: Path) -> KillPoints:
    """Hooks that append every point to log and SIGKILL this process at the first at or after moment's
    (frame, ordinal), that one appended with the phase it died in."""
    def at(point, rename, src):
        if (point["frame"], point["ordinal"]) < (moment["frame"], moment["ordinal"]):
            _append(log, point)
            if rename is not None:
                rename()
            return
        phase = None if rename is None else moment["phase"]
        if phase == "during":
            size = os.path.getsize(src)
            os.truncate(src, int(moment["share"] * size))
        elif phase == "after":
            rename()
        _append(log, {**point, "phase": phase})
        os.kill(os.getpid(), signal.SIGKILL)
    return KillPoints(at)


def install(points: KillPoints) -> None:
    from warpgs.api import Reconstructor
    from warpgs.io.outputs import RunOutputs

    os.replace = points.replace(os.replace)
    Reconstructor.step = points.step(Reconstructor.step)
    RunOutputs.finish = points.finish(RunOutputs.finish)


CHILD_SECONDS = 120  # a run that hangs ends by SIGALRM (exit status -14) instead of holding the test


def _child(request: dict) -> int:
    """In the forked child: the command line of `request`, hooked; returns its exit code."""
    signal.alarm(CHILD_SECONDS)
    out = os.open(request["output"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(out, 1)
    os.dup2(out, 2)
    from warpgs.run import main

    if request.get("moment") is not None:
        install(killer(request["moment"], Path(request["log"])))
    elif request.get("record"):
        install(recorder(Path(request["log"])))
    try:
        return main(request["argv"])
    except BaseException:  # noqa: BLE001 - a traceback is what the tests look for; the code says it happened
        import traceback

        traceback.print_exc()
        return 99
    finally:
        sys.stdout.flush()
        sys.stderr.flush()


def serve() -> None:
    answers = os.fdopen(os.dup(1), "w")  # stdout answers the requests; what else is printed goes to stderr
    os.dup2(2, 1)
    import pyvista  # noqa: F401 - summary.png; with everything else a run imports, once for every child
    import trimesh  # noqa: F401

    import warpgs.io.outputs  # noqa: F401
    import warpgs.io.pictures  # noqa: F401
    import warpgs.pipeline  # noqa: F401
    import warpgs.run  # noqa: F401
    from warpgs.device import init_warp

    init_warp()
    for line in sys.stdin:
        request = json.loads(line)
        pid = os.fork()
        if pid == 0:
            os._exit(_child(request))
        _, status = os.waitpid(pid, 0)
        code = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
        print(json.dumps({"returncode": code}), file=answers, flush=True)


if __name__ == "__main__":
    serve()
