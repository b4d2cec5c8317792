"""The ``tagslam`` command: parses arguments, calls library functions, and is the one error gate.

Known errors (:class:`~tagslam.core.errors.TagslamError`) print one line and exit 2; anything else
is a bug and keeps its traceback. Each subcommand is a module of this package with
``add_parser(command)`` and ``run(args)``; they import the library inside ``run`` so that
``tagslam --help`` answers at once.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from tagslam import package_version
from tagslam.cli import (
    baseline,
    common,
    convert_config,
    demo,
    detect,
    evaluate,
    export,
    inspect,
    localize,
    merge_maps,
    optimize,
    simulate,
    view,
)

log = logging.getLogger("tagslam")


class _Version(argparse.Action):
    """``--version``, reading the installed version only when asked."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, help="show the version and exit")

    def __call__(self, parser: argparse.ArgumentParser, *_: object) -> None:
        print(f"tagslam {package_version()}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tagslam",
        description="Fiducial-marker SLAM: a jointly optimised tag map and trajectory (GTSAM "
        "iSAM2), with the paper's tag chaining for comparison.",
    )
    p.add_argument("--version", action=_Version)
    p.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    parents = [common.verbosity_options()]
    commands = p.add_subparsers(dest="command", required=True)

    def command(name: str, help: str) -> argparse.ArgumentParser:
        return commands.add_parser(name, help=help, parents=parents)

    commands_in_order = (
        simulate,
        baseline,
        optimize,
        localize,
        merge_maps,
        export,
        detect,
        inspect,
    )
    for module in (*commands_in_order, convert_config):
        module.add_parser(command)
    evaluate.add_parsers(command)
    view.add_parser(command)
    demo.add_parser(command)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = (
        logging.WARNING if args.quiet else (logging.INFO if args.verbose == 0 else logging.DEBUG)
    )
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if args.verbose == 0:
        # The library's per-stage info is for -v; the default shows warnings and the summary.
        logging.getLogger("tagslam").setLevel(logging.WARNING)
    from tagslam.core.errors import TagslamError

    try:
        return int(args.func(args) or 0)
    except TagslamError as exc:
        from tagslam.io.compressed import as_given

        print(f"tagslam: error: {as_given(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tagslam: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout closed early (| head): not an error of ours
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - Python flushes stdout at exit
        return 0


if __name__ == "__main__":
    sys.exit(main())
