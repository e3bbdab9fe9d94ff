"""How a tool runs and what its records say of the run: main() ending in one line on bad input, the JSON record
written atomically, and the commit and command that made it."""

from __future__ import annotations

import sys
from pathlib import Path

from warpgs.errors import WarpgsError

__all__ = ["run_tool", "write_result", "git_commit", "command_line"]


def run_tool(main) -> None:
    """Run a tool's main(); input errors end in one line on stderr and the error's exit code."""
    try:
        sys.exit(main())
    except WarpgsError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(err.exit_code)


def write_result(path: Path, result: dict | list) -> Path:
    from warpgs.pipeline import write_json

    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, result)
    return path


def git_commit() -> str:
    """The repository's HEAD commit (short), with '+dirty' if tracked files differ; 'unknown' outside git.
    WARPGS_COMMIT, when set, is taken as it is: for a copy of the tree whose .git is not the checkout's."""
    import os
    import subprocess

    if os.environ.get("WARPGS_COMMIT"):
        return os.environ["WARPGS_COMMIT"]
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def command_line() -> str:
    """The command that ran, for the results table."""
    import shlex

    return "python " + " ".join(shlex.quote(a) for a in sys.argv)
