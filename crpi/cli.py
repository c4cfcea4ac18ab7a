"""The ``crpi`` command: train a policy from samples, and inspect a policy file.

Errors on bad input print one line, ``error: ...``, on stderr and exit with code 2; give
``--debug`` for the traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

EXIT_OK = 0
EXIT_BAD_INPUT = 2

_METHOD_HELP = """\
methods:
  crpi-kmeans     CRPI: graph on the samples nearest K-means centres (default)
  crpi-fcm        CRPI: graph on the samples nearest fuzzy C-means centres
  rpi-random      RPI: graph on a uniform random subset of K samples
  rpi-trajectory  RPI: graph on the trajectory delta-net (--delta)
  lspi-rbf        LSPI with a hand-made Gaussian RBF grid (no graph)
"""


def _scale_arg(text: str) -> str | list[float]:
    if text in ("std", "none"):
        return text
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--scale takes 'std', 'none' or comma-separated factors, got {text!r}"
        ) from None


def build_parser() -> argparse.ArgumentParser:
    from crpi import __version__
    from crpi.basis import EXTENSIONS
    from crpi.graph import LAPLACIANS
    from crpi.train import DEFAULTS, METHODS

    parser = argparse.ArgumentParser(
        prog="crpi",
        description="Clustering-based representation policy iteration: learn a discrete-action "
        "policy from logged transitions.",
    )
    parser.add_argument("--version", action="version", version=f"crpi {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    tr = sub.add_parser(
        "train",
        help="learn a policy from a samples file or CAN logs",
        description="Learn a policy from transitions and write it as a policy .npz. Prints "
        "one JSON line: method, samples, subset_size, features, lspi_iterations, converged, "
        "seconds.",
        epilog=_METHOD_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = tr.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--samples",
        type=Path,
        metavar="FILE.npz",
        help="transitions: states, actions, rewards, next_states, absorbing [, episode]",
    )
    source.add_argument(
        "--from-logs",
        nargs="+",
        type=Path,
        metavar="PATH",
        help="CAN logs or run folders recorded by hil run/collect or can_logger (any "
        "can.LogReader format); the states are rebuilt with the controller's own filter, and "
        "the task's train_settings are the defaults. A hil learn folder (one holding "
        "learn.json) is rebuilt with its recorded settings instead: the learner's fits are "
        "replayed from its episodes' logs (hil.learn.rebuild, imported only then), which "
        "gives the run's final policy exactly; only --method may then be given",
    )
    tr.add_argument(
        "--method",
        choices=list(METHODS),
        help="the learning method [crpi-kmeans; a hil learn folder: the one it recorded]",
    )
    tr.add_argument(
        "--n-subset",
        type=int,
        metavar="K",
        help=f"clusters (crpi) or subset size (rpi-random) [{DEFAULTS['n_subset']}]",
    )
    tr.add_argument(
        "--n-neighbors",
        type=int,
        metavar="k",
        help=f"nearest neighbours in the graph [{DEFAULTS['n_neighbors']}]",
    )
    tr.add_argument(
        "--n-features",
        type=int,
        metavar="l",
        help=f"proto-value functions [{DEFAULTS['n_features']}]",
    )
    tr.add_argument(
        "--sigma",
        type=float,
        metavar="S2",
        help="width of the graph's Gaussian kernel exp(-d^2/sigma), in squared scaled units, "
        "a number > 0 [the median squared distance of the k-NN edges]",
    )
    tr.add_argument(
        "--laplacian", choices=LAPLACIANS, help=f"graph Laplacian [{DEFAULTS['laplacian']}]"
    )
    tr.add_argument(
        "--extension", choices=EXTENSIONS, help=f"out-of-sample extension [{DEFAULTS['extension']}]"
    )
    tr.add_argument(
        "--delta",
        type=float,
        help=f"rpi-trajectory: delta-net radius in scaled units [{DEFAULTS['delta']}]",
    )
    tr.add_argument(
        "--scale",
        type=_scale_arg,
        help="state scaling before distances: std, none, or factors like 3,1 "
        f"[{DEFAULTS['scale']}]",
    )
    tr.add_argument("--gamma", type=float, metavar="G", help=f"discount [{DEFAULTS['gamma']}]")
    tr.add_argument("--ridge", type=float, help=f"LSTDQ ridge [{DEFAULTS['ridge']}]")
    tr.add_argument("--max-iter", type=int, help=f"LSPI iterations [{DEFAULTS['max_iter']}]")
    tr.add_argument(
        "--no-constant", action="store_true", help="do not add a constant feature per action"
    )
    tr.add_argument(
        "--rbf",
        choices=("grid", "lspi-pendulum"),
        help=f"lspi-rbf: the RBF centres [{DEFAULTS['rbf']}]",
    )
    tr.add_argument(
        "--n-actions",
        type=int,
        help="the size of the action set, when the data may miss the highest action",
    )
    tr.add_argument(
        "--task",
        help="task name to record in the policy file; with --from-logs, the task the logs "
        "must be of (default: read from the logs)",
    )
    tr.add_argument("--seed", type=int, metavar="S", help="random seed for the subsampling")
    tr.add_argument(
        "--out",
        required=True,
        type=Path,
        metavar="POLICY.npz",
        help="where to write the policy (written atomically)",
    )

    ex = sub.add_parser(
        "extract",
        help="turn CAN logs into a samples file",
        description="Rebuild the controller's cycles from CAN logs (files or run folders, any "
        "can.LogReader format) with the controller's own Kalman filter, read the actions from "
        "the command frames, reward and absorbing from the task, episodes from resets, "
        "faults and Sync counter gaps, and write the transitions as a samples .npz. Prints "
        "one JSON line: what was read, counted and dropped.",
    )
    ex.add_argument("--from-logs", nargs="+", type=Path, required=True, metavar="PATH")
    ex.add_argument("--task", choices=("cartpole", "p3at"), help="[read from the logs]")
    ex.add_argument("--out", required=True, type=Path, metavar="SAMPLES.npz")

    info = sub.add_parser(
        "info", help="describe a policy file", description="Print a policy file's metadata as JSON."
    )
    info.add_argument("policy", type=Path, metavar="POLICY.npz")
    return parser


def _check_out(out: Path) -> None:
    """Refuse an ``--out`` that cannot be written, before any work is done."""
    if out.is_dir():
        raise FileExistsError(f"--out {out} is a folder; name the file to write")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"the folder of --out {out} does not exist")


def _cmd_train(args: argparse.Namespace) -> int:
    from crpi.samples import Samples
    from crpi.train import train

    _check_out(args.out)
    log_report = None
    task_defaults: dict[str, Any] = {}
    if args.from_logs is not None and len(args.from_logs) == 1:
        if (Path(args.from_logs[0]) / "learn.json").is_file():
            return _rebuild_learn_run(args)
    if args.from_logs is not None:
        samples, log_report = _samples_from_logs(args.from_logs, args.task, args.n_actions)
        args.task = log_report["task"]
        from hil.tasks import get_task

        task_defaults = dict(get_task(args.task).train_settings)
    else:
        samples = Samples.load(args.samples, n_actions=args.n_actions)
    overrides: dict[str, Any] = {
        "n_subset": args.n_subset,
        "n_neighbors": args.n_neighbors,
        "n_features": args.n_features,
        "sigma": args.sigma,
        "laplacian": args.laplacian,
        "extension": args.extension,
        "delta": args.delta,
        "scale": args.scale,
        "gamma": args.gamma,
        "ridge": args.ridge,
        "max_iter": args.max_iter,
        "rbf": args.rbf,
    }
    for key, value in task_defaults.items():
        if overrides.get(key) is None:
            overrides[key] = value
    if args.no_constant:
        overrides["constant"] = False
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        method = args.method or "crpi-kmeans"
        policy, info = train(samples, method, seed=args.seed, task=args.task, **overrides)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    policy.save(args.out)
    keys = (
        "method",
        "samples",
        "subset_size",
        "features",
        "lspi_iterations",
        "converged",
        "seconds",
    )
    out = {k: info[k] for k in keys}
    if log_report is not None:
        out["task"] = log_report["task"]
        out["logs"] = {k: v for k, v in log_report.items() if k != "files"}
    print(json.dumps(out))
    return EXIT_OK


def _rebuild_learn_run(args: argparse.Namespace) -> int:
    """``crpi train --from-logs DIR`` on a ``hil learn`` folder: its final policy, rebuilt.
    The learner lives with the controller; the library itself never imports it."""
    from hil.learn import rebuild

    given = [
        "--" + k.replace("_", "-")
        for k in ("n_subset", "n_neighbors", "n_features", "laplacian", "extension", "delta",
                  "scale", "gamma", "ridge", "max_iter", "rbf", "sigma", "seed", "task")
        if getattr(args, k, None) is not None
    ] + (["--no-constant"] if args.no_constant else [])  # fmt: skip
    if given:
        raise ValueError(
            f"{args.from_logs[0]} is a hil learn folder, rebuilt with the settings it recorded; "
            f"only --method may be given, not {', '.join(given)}"
        )
    method = args.method  # None: the method the run recorded
    policy, info = rebuild(Path(args.from_logs[0]), method=method)
    policy.save(args.out)
    print(
        json.dumps({"rebuilt": str(args.from_logs[0]), "out": str(args.out), **info}, default=str)
    )
    return EXIT_OK


def _samples_from_logs(paths: list[Path], task: str | None, n_actions: int | None) -> Any:
    """Samples and the report from CAN logs. The log replay lives with the controller
    (``hil.logs``: the same estimator and task code as the online loop); the learning
    library itself never imports it."""
    from crpi.samples import Samples
    from hil.logs import extract
    from hil.tasks import get_task

    if task is not None:
        get_task(task)  # ValueError for an unknown task
    arrays, report = extract(paths, task)
    for key in ("cut_files", "bad_crc", "unknown_ids", "late_answers", "sync_gaps"):
        if report[key]:
            print(f"warning: logs: {key} = {report[key]}", file=sys.stderr)
    n = n_actions if n_actions is not None else get_task(report["task"]).n_actions
    return Samples(**arrays, n_actions=n), report


def _cmd_extract(args: argparse.Namespace) -> int:
    _check_out(args.out)
    samples, report = _samples_from_logs(args.from_logs, args.task, None)
    samples.save(args.out)
    print(json.dumps({"out": str(args.out), **{k: v for k, v in report.items() if k != "files"}}))
    return EXIT_OK


def _cmd_info(args: argparse.Namespace) -> int:
    from crpi.policy import load_policy

    policy = load_policy(args.policy)
    print(json.dumps(policy.metadata(), indent=2, sort_keys=True))
    return EXIT_OK


def error_line(exc: BaseException, known: tuple[type[BaseException], ...] = ()) -> str:
    """The one line ``error: ...`` for an exception: its message for the expected kinds
    (``known``), else its type as well; never more than one line."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, MemoryError):
        text = f"out of memory ({text}); the input asks for more than this machine has"
    elif isinstance(exc, RecursionError):
        text = f"input nested too deep ({text})"
    elif not isinstance(exc, known):
        text = f"{type(exc).__name__}: {text} (give --debug for the traceback)"
    return f"error: {text}"


def main(argv: Sequence[str] | None = None) -> int:
    from crpi.errors import CRPIError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "train":
            return _cmd_train(args)
        if args.command == "extract":
            return _cmd_extract(args)
        return _cmd_info(args)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if args.debug:
            raise
        print(error_line(exc, known=(CRPIError, OSError, ValueError)), file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
