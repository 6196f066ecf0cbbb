"""The ``cellmap`` command line: argument parsing and wiring only.

Every subcommand lives in one of the sections below (models, images, solver, pipeline). Handlers import
their packages lazily so that ``cellmap --help`` and the image path never import dolfinx or gmsh.
Errors are one line on stderr and a non-zero exit; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

EXIT_ERROR = 1
EXIT_USAGE = 2


class CellmapArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error message (its default already exits with code 2)."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _float_list(text: str) -> list[float]:
    """Parse ``"1,2.5,3"`` into floats (for flags such as ``--densities-per-mm2``)."""
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _xy_pair(text: str) -> tuple[float, float]:
    """Parse ``"X,Y"`` (µm) into a pair of floats."""
    parts = text.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"expected X,Y in µm, got {text!r}")
    try:
        return float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y in µm, got {text!r}") from None


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def add_command(sub, name: str, help_text: str, handler, **kwargs) -> argparse.ArgumentParser:
    """Add subcommand ``name`` running ``handler(args)``; it also accepts ``--debug`` after its name."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show tracebacks instead of one-line errors")
    parser = sub.add_parser(name, help=help_text, description=help_text, parents=[common], **kwargs)
    parser.set_defaults(handler=handler)
    return parser


# ----------------------------------------------------------------------------------------------------
# models: psi, density, bench psi
# ----------------------------------------------------------------------------------------------------


def _add_models_commands(sub, bench_sub) -> None:
    """Register the commands backed by :mod:`models` (issue 2)."""


# ----------------------------------------------------------------------------------------------------
# images: segment, overlay, bench segmentation
# ----------------------------------------------------------------------------------------------------


def _add_image_commands(sub, bench_sub) -> None:
    """Register the commands backed by :mod:`cellmap` images, measurements and overlays (issue 3)."""


# ----------------------------------------------------------------------------------------------------
# solver: validate, simulate, bench fsi
# ----------------------------------------------------------------------------------------------------


def _add_solver_commands(sub, bench_sub) -> None:
    """Register the commands backed by :mod:`fsi` (issue 4)."""


# ----------------------------------------------------------------------------------------------------
# pipeline: calibrate, analyze, cache
# ----------------------------------------------------------------------------------------------------


def _add_pipeline_commands(sub, bench_sub) -> None:
    """Register the commands that join the three parts (issue 5)."""


# ----------------------------------------------------------------------------------------------------
# wiring
# ----------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = CellmapArgumentParser(
        prog="cellmap",
        description="Per-cell hydrodynamic influence factor psi and effective shear stress for adherent "
        "cells in flow chambers.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=CellmapArgumentParser)
    bench = sub.add_parser("bench", help="speed and accuracy benchmarks that write CSVs and charts")
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCHMARK", parser_class=CellmapArgumentParser)
    bench.set_defaults(handler=lambda args: bench.print_help() or EXIT_USAGE)
    _add_models_commands(sub, bench_sub)
    _add_image_commands(sub, bench_sub)
    _add_solver_commands(sub, bench_sub)
    _add_pipeline_commands(sub, bench_sub)
    return parser


def _version() -> str:
    from cellmap import __version__

    return f"cellmap {__version__}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Callable[[argparse.Namespace], int | None] | None = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(handler(args) or 0)
    except KeyboardInterrupt:
        print("cellmap: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # one clear line for every failure, the traceback only on request
        if getattr(args, "debug", False):
            raise
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"cellmap {args.command}: error: {message}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
