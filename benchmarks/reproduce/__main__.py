"""``python -m benchmarks.reproduce``: see ``benchmarks.reproduce.cli``."""

from benchmarks.reproduce.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
