"""``python -m hil.recording bench [...]``, the old name of ``python -m benchmarks.recording``.

The benchmark lives in the source checkout's ``benchmarks`` package, which an installed
``hil`` does not have: it is imported only here, when the command runs, and its absence is
reported in one line.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.recording")
    sub = parser.add_subparsers(dest="command", required=True)
    # Its options are benchmarks.recording's (``bench --help`` lists them).
    sub.add_parser(
        "bench",
        help="measure the cost of RunRecorder.cycle() (now python -m benchmarks.recording)",
        add_help=False,
    )
    _, rest = parser.parse_known_args(argv)
    try:
        from benchmarks.recording import main as bench_main
    except ModuleNotFoundError as exc:
        if exc.name not in ("benchmarks", "benchmarks.recording"):
            raise
        print(
            "error: python -m hil.recording bench runs python -m benchmarks.recording, and the "
            "benchmarks package is not importable here; it is part of the source checkout, not "
            "of the installed hil: run the command from the repository root (or put it on "
            "PYTHONPATH)",
            file=sys.stderr,
        )
        return 2
    return bench_main(rest, prog="python -m hil.recording bench")


if __name__ == "__main__":  # pragma: no cover - a measurement, not a test
    raise SystemExit(main())
