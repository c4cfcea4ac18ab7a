"""Run ``hil ARGS...`` once the node is up: import first, wait for a file, then run.

    python scripts/after_node.py --ready-file PATH [--timeout S] -- hil run ARGS...

Inside the VM of ``scripts/vm`` (TCG, no KVM) a Python process takes about a minute to import
the controller, and ``firmware-sim serve`` about as long to start. Started one after the
other, the two minutes add up; ``hil run`` cannot simply start at the same time, because its
loop would send its first Syncs before the node listens (and fault after 3 cycles). This
launcher imports what ``hil run`` imports while the node starts, waits (bounded) until
PATH exists (``scripts/vcan_runs.py`` creates it when ``firmware-sim serve`` has printed its
ready line: its bus is open), and then calls the ``hil`` command's own entry point
(``hil.cli.main``, what the ``hil`` console script calls) with ARGS: the same run, in one
process. Exit code 4 (``hil run``'s "no bus") when PATH did not appear in time.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        print("error: usage: after_node.py --ready-file PATH -- hil ARGS...", file=sys.stderr)
        return 2
    split = argv.index("--")
    ap = argparse.ArgumentParser(prog="scripts/after_node.py", description=__doc__)
    ap.add_argument("--ready-file", type=Path, required=True)
    ap.add_argument("--timeout", type=float, default=900.0)
    args = ap.parse_args(argv[:split])
    command = argv[split + 1 :]
    if command[:1] != ["hil"]:
        print("error: the command must be hil ...", file=sys.stderr)
        return 2
    # hil run's imports, done while the node starts
    import crpi  # noqa: F401
    import hil.cli
    import hil.loop
    import hil.recording
    import hil.run

    end = time.monotonic() + args.timeout
    while not args.ready_file.exists():
        if time.monotonic() > end:
            print(f"error: {args.ready_file} did not appear in {args.timeout:g} s", file=sys.stderr)
            return 4
        time.sleep(0.05)
    return hil.cli.main(command[1:])


if __name__ == "__main__":
    sys.exit(main())
