"""The command line: `python -m warpgs.run SCENE.yaml [--out DIR] [--max-frames N] [--device cpu|cuda:0] [--resume]`.
`--set SECTION.KEY=VALUE` sets any other setting of the scene file.
With `--viewer rerun` (or `--connect URL`) the run is shown live in Rerun and recorded to run.rrd.

Every error caused by the input ends in one line on stderr naming the file and what is wrong, and a
non-zero exit code (2: scene file or options, 3: data); output already written stays valid.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import ConfigError, WarpgsError
from .overrides import SET_HELP, setting_argument

__all__ = ["main"]


class _ArgumentParser(argparse.ArgumentParser):
    def error(self, message):  # argparse exits with 2 too; keep our one-line format
        self.print_usage(sys.stderr)
        raise ConfigError("command line", "", message)


def _parser() -> argparse.ArgumentParser:
    from . import __version__

    # the name it was started by: the console script, or the module
    prog = "warpgs" if Path(sys.argv[0]).name == "warpgs" else "python -m warpgs.run"
    p = _ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"warpgs {__version__}")
    p.add_argument("scene", help="scene file (YAML), or the name of a built-in scene such as 'room'")
    p.add_argument("--out", help="output folder (default: output.folder of the scene file, else out/<scene>)")
    p.add_argument("--max-frames", type=int, help="stop after this many frames")
    p.add_argument("--device", help="auto, cpu, cuda or cuda:N (default: device of the scene file)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (for logs)")
    p.add_argument("--viewer", choices=("none", "rerun"),
                   help="rerun: watch the run in a Rerun viewer it starts, recorded to run.rrd in the output folder "
                        "(default: output.viewer of the scene file; needs pip install 'warpgs[viewer]')")
    p.add_argument("--connect", metavar="URL",
                   help="stream to the Rerun viewer listening here (e.g. rerun+http://127.0.0.1:9876/proxy) "
                        "instead of starting one; implies --viewer rerun")
    p.add_argument("--resume", action="store_true",
                   help="continue from the checkpoint in the output folder (written every output.layer_every frames)")
    p.add_argument("--set", action="append", default=[], type=setting_argument, metavar="SECTION.KEY=VALUE",
                   help=SET_HELP)
    return p


def _load(args):
    from .config import load_config

    # --set first: the options named for a setting say it last
    overrides = dict(args.set)
    for key, value in (("source.max_frames", args.max_frames), ("device", args.device), ("output.folder", args.out),
                       ("output.progress", False if args.no_progress else None), ("output.viewer", args.viewer),
                       ("output.connect", args.connect)):
        if value is not None:
            overrides[key] = value
    if args.connect is not None:
        overrides.setdefault("output.viewer", "rerun")
    # a file, or a built-in scene's name: room, studio, room_kinect, ...
    return load_config(args.scene, overrides)


def main(argv: list[str] | None = None) -> int:
    try:
        args = _parser().parse_args(argv)
        cfg = _load(args)
        from .pipeline import run_scene

        summary = run_scene(cfg, resume=args.resume)
    except WarpgsError as err:
        print(f"warpgs: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print("warpgs: interrupted; output written so far is kept (continue with --resume)", file=sys.stderr)
        return 130
    from .pipeline import format_summary

    if not summary.get("already_finished"):  # else the one line run_scene printed says it all
        print(format_summary(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
