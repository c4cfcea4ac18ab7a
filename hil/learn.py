"""``hil learn``: learn a controller on the rig itself, from a few dozen resets.

It alternates episodes on the rig, retraining with CRPI and evaluation episodes of the greedy
policy (hil.learning.learn), until an evaluation meets the task's goal or the budget
(resets, rig minutes) is spent. Every episode, evaluation included, is one reset:

* --manual-reset (a real rig): before each episode the stop command goes out (enable 0),
  one line on stderr says what to set and ends with "press Enter", one line is read from
  stdin, then the loop reads 3 frames at rest (3 periods; the filter's warm-up) and acts on
  the 4th. The start is checked first: outside the task's person-like box where it was left,
  or still moving at the end of the warm-up, one line says why and asks again (nothing
  enabled goes out; not an episode, not a reset; the 20th refusal in a row stops the run);
* otherwise (the emulator): the start is staged through SimControl (commands 2 and 3) and
  set; a start the learner does not ask for is drawn from Task.person_start, what a person
  could set by hand, never from the wide exploration box.

Each episode is one recorded controller run (episodes/NNNN-<kind>/: can.log, rerun run.rrd,
run.json, summary.json); the learner trains on the samples replayed from those CAN logs
(hil.logs), exactly what crpi train --from-logs reads, so that the
final policy can be rebuilt from the folder (crpi train --from-logs DIR). learn.json holds the
settings, one row per iteration and one per episode, rewritten atomically after each
episode; best.npz is the best policy so far. --resume DIR continues a stopped run with its
recorded settings (docs/learn.md).

Exit codes: 0 the goal was reached, 1 the budget ran out first (the best policy so far is
written all the same), 2 bad input, 3 a safety check stopped an episode (or the operator's
start was refused 20 times in a row), 4 no bus, 5 the bus was lost, 130 SIGINT, 143 SIGTERM
(the stop command was sent, the folder is consistent).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from hil.bus import add_bus_options
from hil.episodes import Episodes, Stopped, ask_operator, say
from hil.learning import (
    DEFAULT_STRATEGY,
    STRATEGIES,
    Budget,
    EpisodeRequest,
    EpisodeResult,
    RecordedEpisode,
    strategy_name,
)
from hil.learning.api import WARMUP_CYCLES
from hil.tasks import TASKS, Task, get_task

LEARN_JSON = "learn.json"
BEST = "best.npz"
FORMAT = 1


class LearnError(ValueError):
    """Bad input to ``hil learn``: ``error: ...`` and exit code 2."""


class CanRig:
    """Episodes over a python-can bus, one recorded controller run each."""

    def __init__(
        self,
        task: Task,
        folder: Path,
        *,
        interface: str | None,
        channel: str | None,
        mode: str,
        manual_reset: bool,
        seed: int,
        first_index: int = 0,
        stdin: TextIO | None = None,
        signals: Signals | None = None,
    ) -> None:
        self.task = task
        self.folder = folder
        self.interface = interface
        self.channel = channel
        self.mode = mode
        self.manual_reset = manual_reset
        self.seed = seed
        self.index = first_index
        self.stdin = stdin if stdin is not None else sys.stdin
        self.signals = signals
        self.last_refusals = 0  # starts refused before the last episode's (--manual-reset)

    def episode_folder(self, index: int, kind: str) -> Path:
        return self.folder / "episodes" / f"{index:04d}-{kind}"

    def run_episode(self, request: EpisodeRequest) -> EpisodeResult:
        if self.signals is not None:
            self.signals.check()  # one that came during the training before this episode
        index = self.index
        self.index += 1
        start: np.ndarray | None = None
        if request.start is not None:
            start = np.asarray(request.start, dtype=np.float64)
        elif not self.manual_reset:
            start = self.task.person_start(np.random.default_rng([self.seed, 7, index]))
        header = f"hil learn: episode {index + 1} ({request.label or request.kind})"
        manual = self.manual_reset
        hook = Episodes(
            self.task,
            max_steps=request.max_steps,
            header=lambda n: header,
            manual=manual,
            check=manual,
            start=start,
            prompt=lambda text: ask_operator(text, self.stdin),
            signals=self.signals,
        )
        folder = self.episode_folder(index, request.kind)
        try:
            summary = self._execute(request, hook, folder, index, start)
        finally:
            if self.signals is not None:
                self.signals.controller = None
        if self.signals is not None:
            self.signals.check()  # one that came while the run was closing
        code = int(summary.get("exit_code", 0) or 0)
        if "error" in summary:
            raise Stopped(code, str(summary["error"]))
        if code != 0 or not hook.ended:
            reason = summary.get("fault_reason") or f"the episode ended with exit code {code}"
            raise Stopped(code if code else 3, str(reason))
        samples = episode_samples(self.task, folder)
        readings, commands = episode_trace(self.task, folder)
        self.last_refusals = hook.refusals
        cycles = int(summary["cycles"]) - hook.cycles_refused  # the refused starts' are not
        return EpisodeResult(
            samples=samples,
            steps=hook.steps,
            cycles=cycles,
            rig_seconds=cycles * self.task.period,
            start=None if start is None else [float(v) for v in start],
            outcome=self.task.episode_outcome(hook.steps, hook.absorbed),
            readings=readings,
            commands=commands,
        )

    def _execute(
        self,
        request: EpisodeRequest,
        hook: Episodes,
        folder: Path,
        index: int,
        start: np.ndarray | None,
    ) -> dict[str, Any]:
        from hil.loop import LoopConfig
        from hil.run import execute

        config = LoopConfig(
            period=self.task.period,
            mode=self.mode,
            status_interval=0,
            warmup_cycles=WARMUP_CYCLES,
            # Lockstep has no deadline (the plant waits for the Sync): a loaded machine must
            # not turn a slow answer into a fault that ends the learning run.
        )
        return execute(
            self.task,
            request.policy,
            interface=self.interface,
            channel=self.channel,
            config=config,
            record=folder,
            metadata={
                "learn": True,
                "episode": index,
                "kind": request.kind,
                "label": request.label,
                "start": None if start is None else [float(v) for v in start],
                "max_steps": request.max_steps,
            },
            episodes=hook,
            log=say,
            signals=self.signals is None,  # hil learn's own handler forwards them
        )


def episode_samples(task: Task, folder: Path) -> dict[str, np.ndarray]:
    """The samples of one episode, replayed from its CAN log (empty if it never acted)."""
    from crpi import SAMPLE_FIELDS
    from hil.logs import LogError, extract

    try:
        arrays, _ = extract([folder], task.name)
    except LogError as exc:
        if "no usable cycle" not in str(exc):
            raise
        d = task.state_dim
        return {
            "states": np.empty((0, d)),
            "actions": np.empty(0, dtype=np.int64),
            "rewards": np.empty(0),
            "next_states": np.empty((0, d)),
            "absorbing": np.empty(0, dtype=bool),
        }
    return {k: arrays[k] for k in SAMPLE_FIELDS}


def episode_trace(task: Task, folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """The raw encoder readings and the commands of one episode, cycle by cycle, replayed from
    its CAN log (:attr:`hil.learning.api.EpisodeResult.readings` and ``commands``): the cycles
    of the log's last episode (after the staged reset)."""
    from hil.logs import LogError, command_resolution, load_cycles
    from hil.logs import _episode_of as episode_of

    try:
        _, cycles, _ = load_cycles(folder, task.name)
    except LogError:
        cycles = []
    last = cycles[-1].episode if cycles else 0
    ep = episode_of(task, [c for c in cycles if c.episode == last], command_resolution(task))
    return ep.readings, ep.commands


# --------------------------------------------------------------------------- the run folder
def emulator_command(
    task: str, channel: str, record: Path, out: Path, *, seed: int, extra: Sequence[str] = ()
) -> list[str]:
    """The ``hil learn`` command line against an emulator's SLCAN pty in lockstep, quiet:
    what ``hil demo --train``, ``hil.policies.build`` and ``benchmarks.learn`` run."""
    return [
        sys.executable, "-m", "hil.cli", "learn", "--task", task, "--interface", "slcan",
        "--channel", channel, "--mode", "lockstep", "--seed", str(seed), "--record",
        str(record), "--out", str(out), "--quiet", *extra,
    ]  # fmt: skip


def _episode_row(
    index: int, rec: RecordedEpisode, folder: Path, root: Path, refused_starts: int = 0
) -> dict[str, Any]:
    r = rec.result
    return {
        "index": index,
        "iteration": rec.iteration,
        "kind": rec.kind,
        "label": rec.label,
        "folder": str(folder.relative_to(root)),
        "start": r.start,
        "steps": r.steps,
        "cycles": r.cycles,
        "rig_seconds": round(r.rig_seconds, 3),
        "samples": len(r.samples["actions"]),
        "outcome": r.outcome,
        "refused_starts": int(refused_starts),
    }


class LearnFolder:
    """``learn.json`` and ``best.npz`` of a learning run, always consistent on disk."""

    def __init__(self, root: Path, settings: dict[str, Any]) -> None:
        self.root = root
        self.settings = settings
        self.episodes: list[dict[str, Any]] = []
        self.iterations: list[dict[str, Any]] = []
        self.status = "running"
        self.best_iteration: int | None = None
        self.started = time.time()

    @property
    def path(self) -> Path:
        return self.root / LEARN_JSON

    def write(self, **extra: Any) -> None:
        from hil.recording import write_json_atomic

        totals = {
            "resets": len(self.episodes),
            "rig_seconds": round(sum(e["rig_seconds"] for e in self.episodes), 3),
            "cycles": int(sum(e["cycles"] for e in self.episodes)),
            "samples": int(sum(e["samples"] for e in self.episodes)),
            "iterations": len(self.iterations),
        }
        write_json_atomic(
            self.path,
            {
                "format": FORMAT,
                "task": self.settings["task"],
                "settings": self.settings,
                "status": self.status,
                "best_iteration": self.best_iteration,
                "totals": totals,
                "iterations": self.iterations,
                "episodes": self.episodes,
                **extra,
            },
        )

    @classmethod
    def load(cls, root: Path) -> tuple[LearnFolder, list[RecordedEpisode]]:
        """A stopped run: its settings, rows and episodes (samples replayed from the logs)."""
        path = root / LEARN_JSON
        if not root.is_dir():
            raise LearnError(f"--resume {root}: no such folder")
        if not path.is_file():
            raise LearnError(f"--resume {root}: no {LEARN_JSON} there (not a hil learn folder)")
        try:
            doc = json.loads(path.read_text())
            settings = doc["settings"]
            task = get_task(settings["task"])
        except (ValueError, KeyError, TypeError) as exc:
            raise LearnError(f"{path}: not a readable {LEARN_JSON} ({exc})") from None
        lf = cls(root, settings)
        lf.iterations = list(doc.get("iterations", []))
        lf.best_iteration = doc.get("best_iteration")
        history: list[RecordedEpisode] = []
        for row in doc.get("episodes", []):
            folder = root / row["folder"]
            samples = episode_samples(task, folder)
            readings, commands = episode_trace(task, folder)
            result = EpisodeResult(
                samples=samples,
                steps=int(row["steps"]),
                cycles=int(row["cycles"]),
                rig_seconds=float(row["rig_seconds"]),
                start=row.get("start"),
                outcome=dict(row.get("outcome") or {}),
                readings=readings,
                commands=commands,
            )
            history.append(
                RecordedEpisode(int(row["iteration"]), row["kind"], row["label"], result)
            )
            lf.episodes.append(row)
        return lf, history


def make_learner_from(settings: dict[str, Any]) -> Any:
    """The learner a run's settings describe (``settings["learner"]``: its ``strategy``, an
    alias included, and its options)."""
    from hil.learning import make_learner

    options = dict(settings.get("learner") or {})
    strategy = options.pop("strategy", DEFAULT_STRATEGY)
    try:
        return make_learner(
            settings["task"], settings["method"], seed=int(settings["seed"]),
            goal_cycles=int(settings["goal_cycles"]), strategy=strategy, **options,
        )  # fmt: skip
    except ValueError as exc:
        raise LearnError(str(exc)) from None


def rebuild(root: Path, *, method: str | None = None) -> tuple[Any, dict[str, Any]]:
    """The final (best) policy of a learning run, rebuilt from its CAN logs and settings:
    the learner's fits are replayed in order (the warm start carries) up to the best
    iteration. ``method`` fits another ``crpi.train`` method on the same episodes instead
    (the baselines of ``benchmarks.learn``). Returns (policy, info)."""
    lf, history = LearnFolder.load(root)
    if lf.best_iteration is None:
        raise LearnError(f"{root}: no iteration was evaluated, so there is no policy to rebuild")
    settings = dict(lf.settings)
    if method is not None:
        settings["method"] = method
    learner = make_learner_from(settings)
    policy = info = None
    for row in lf.iterations:
        it = int(row["iteration"])
        policy, info = learner.fit(it, history[: int(row["episodes_for_fit"])])
        if it == lf.best_iteration:
            break
    assert policy is not None
    return policy, {"iteration": lf.best_iteration, **(info or {})}


# --------------------------------------------------------------------------- the command
class Signals:
    """SIGINT and SIGTERM for the whole of ``hil learn``, in one handler.

    During an episode the running controller is asked to stop (it finishes its cycle and
    sends the stop command); at the operator's prompt :class:`Stopped` is raised at once.
    Between episodes it is raised at the next safe point: when the training in progress ends
    (an exception raised inside joblib's worker management or a thread's start leaves
    them half made: seen as "cannot join thread before it is started" and as a Stopped that
    escaped every handler), at the next episode's start, and when a :meth:`bookkeeping`
    block ends, so that ``learn.json`` and ``best.npz`` are always written together."""

    def __init__(self) -> None:
        self.previous: dict[int, Any] = {}
        self.code: int | None = None
        self.controller: Any = None  # the controller of the running episode
        self.prompting = False  # waiting for the operator's Enter
        self._critical = 0
        self._raised = False
        self._told = False  # the deferred stop was announced

    def handler(self, signum: int, frame: Any) -> None:
        from hil.loop import ExitCode

        code = 143 if signum == signal.SIGTERM else 130
        if self.code is None:
            self.code = code
        if self.controller is not None and not self.prompting:
            self.controller.request_stop(ExitCode(code))
            return
        if self.prompting and self._critical == 0 and not self._raised:
            self._raised = True
            raise Stopped(code, "interrupted")  # the operator's prompt: nothing else runs
        if not self._told and not self._raised:
            self._told = True
            print(
                "hil learn: stopping once the work in progress (a training, or writing the "
                "run folder) ends",
                file=sys.stderr,
                flush=True,
            )

    def check(self) -> None:
        """Raise :class:`Stopped` if a signal came (once: the stop is then under way)."""
        if self.code is not None and not self._raised:
            self._raised = True
            raise Stopped(self.code, "interrupted")

    @contextmanager
    def bookkeeping(self) -> Iterator[None]:
        self._critical += 1
        try:
            yield
        finally:
            self._critical -= 1
        if self._critical == 0:
            self.check()

    def install(self) -> None:
        for s in (signal.SIGINT, signal.SIGTERM):
            self.previous.setdefault(s, signal.getsignal(s))
            signal.signal(s, self.handler)

    def restore(self) -> None:
        for s, h in self.previous.items():
            signal.signal(s, h)


def _check(args: argparse.Namespace, task: Task) -> None:
    if args.max_resets is not None and args.max_resets < 1:
        raise LearnError(f"--max-resets must be >= 1, got {args.max_resets}")
    if args.max_minutes is not None and not args.max_minutes > 0:
        raise LearnError(f"--max-minutes must be > 0, got {args.max_minutes}")
    if args.goal_cycles is not None and args.goal_cycles < 1:
        raise LearnError(f"--goal-cycles must be >= 1, got {args.goal_cycles}")
    if args.interface is None and args.channel is None:
        import can

        cfg = can.util.load_config()
        if not cfg.get("interface") or cfg.get("channel") is None:
            raise LearnError(
                "no bus: give --interface and --channel (or configure python-can: "
                "CAN_INTERFACE/CAN_CHANNEL, can.rc)"
            )
    elif args.channel is None and args.interface not in ("virtual",):
        raise LearnError(f"--channel is needed with --interface {args.interface}")
    out = Path(args.out)
    if out.is_dir():
        raise LearnError(f"--out {out} is a folder; name the policy file to write")
    if not out.parent.is_dir():
        raise LearnError(f"the folder of --out {out} does not exist")


# Options whose value a resumed run takes from its learn.json: given again, they must agree.
RESUME_FIXED: dict[str, str | tuple[str, str]] = {
    "method": "method",
    "seed": "seed",
    "goal_cycles": "goal_cycles",
    "strategy": ("learner", "strategy"),
}


def _resume_settings(args: argparse.Namespace, lf: LearnFolder, task: Task) -> dict[str, Any]:
    settings = lf.settings
    if settings["task"] != task.name:
        raise LearnError(
            f"--resume {lf.root} is a learning run of task {settings['task']}, not {task.name}"
        )
    for option, key in RESUME_FIXED.items():
        given = getattr(args, option)
        recorded = settings[key[0]].get(key[1]) if isinstance(key, tuple) else settings[key]
        if option == "strategy" and recorded is not None:
            recorded = strategy_name(recorded)  # a run recorded under an alias
        if given is not None and given != recorded:
            flag = "--" + option.replace("_", "-")
            raise LearnError(
                f"{flag} {given} differs from the run being resumed ({recorded}); "
                f"a resumed run keeps its settings (leave {flag} out)"
            )
    if args.manual_reset and not settings["manual_reset"]:
        raise LearnError("--manual-reset: the run being resumed used the emulator's resets")
    for key, value in (("max_resets", args.max_resets), ("max_minutes", args.max_minutes)):
        if value is not None:  # a resumed run may be given a larger budget
            settings[key] = value
    settings["interface"], settings["channel"] = args.interface, args.channel
    settings["mode"] = args.mode
    return settings


def _set_aside_cut_episodes(root: Path, listed: int) -> list[str]:
    """Episode folders past the ``listed`` ones that learn.json counts (an episode a signal
    cut short) go to ``interrupted/``: kept, never used, and their index runs again."""
    moved: list[str] = []
    folder = root / "episodes"
    if not folder.is_dir():
        return moved
    for d in sorted(folder.iterdir()):
        head = d.name.split("-", 1)[0]
        if d.is_dir() and head.isdigit() and int(head) >= listed:
            dest = root / "interrupted" / d.name
            n = 1
            while dest.exists():
                n += 1
                dest = root / "interrupted" / f"{d.name}-{n}"
            dest.parent.mkdir(exist_ok=True)
            d.rename(dest)
            moved.append(str(dest.relative_to(root)))
    return moved


def _copy_atomic(src: Path, dest: Path) -> None:
    import shutil

    from crpi._io import atomic_write

    def copy(fh: Any) -> None:
        with open(src, "rb") as s:
            shutil.copyfileobj(s, fh)

    atomic_write(dest, copy)


def learn_command(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from hil.learning import learn
    from hil.recording import default_run_folder, write_json_atomic

    task = get_task(args.task)
    _check(args, task)
    if args.resume is not None:
        root = Path(args.resume)
        lf, history = LearnFolder.load(root)
        settings = _resume_settings(args, lf, task)
        while lf.iterations and lf.iterations[-1].get("evaluation") is None:
            lf.iterations.pop()  # a fit the budget left unevaluated: evaluated now
            lf.best_iteration = lf.iterations[-1]["best_iteration"] if lf.iterations else None
    else:
        root = Path(args.record) if args.record else default_run_folder(f"{task.name}-learn")
        if root.exists() and any(root.iterdir()):
            raise LearnError(f"--record {root} exists and is not empty (use --resume to continue)")
        settings = {
            "task": task.name,
            "method": args.method or "crpi-kmeans",
            "seed": 0 if args.seed is None else int(args.seed),
            "goal_cycles": int(args.goal_cycles or 2000),
            "max_resets": args.max_resets or task.learn_max_resets,
            "max_minutes": args.max_minutes or task.learn_max_minutes,
            "mode": args.mode,
            "manual_reset": bool(args.manual_reset),
            "interface": args.interface,
            "channel": args.channel,
            "learner": {"strategy": args.strategy or DEFAULT_STRATEGY},
        }
        history = []
        lf = LearnFolder(root, settings)
    learner = make_learner_from(settings)  # bad settings fail here, before anything moves
    if args.resume is None and hasattr(learner, "recorded_options"):
        # every option, so that a rebuild or a resume uses these, not later defaults
        settings["learner"].update(learner.recorded_options())
    from hil.run import mode_text

    resets = "by hand (--manual-reset)" if settings["manual_reset"] else "through SimControl"
    print(
        f"hil learn: task {task.name}, mode {mode_text(settings['mode'], task.period)}, "
        f"resets {resets}",
        file=sys.stderr,
        flush=True,
    )
    root.mkdir(parents=True, exist_ok=True)
    moved = _set_aside_cut_episodes(root, len(history)) if args.resume is not None else []
    if moved:
        say(f"hil learn: set aside {len(moved)} cut episode(s): {', '.join(moved)}")
    if args.resume is not None:
        say(
            f"hil learn: resuming {root}: replaying {len(history)} episode(s) from their CAN "
            f"logs and the learner's fits of {len(lf.iterations)} iteration(s)"
        )
    write_json_atomic(root / "run.json", {"command": "hil learn", **settings})
    lf.status = "running"
    lf.write()
    signals = Signals()
    budget = Budget(
        max_resets=int(settings["max_resets"]),
        max_rig_seconds=float(settings["max_minutes"]) * 60.0,
    )
    rig = CanRig(
        task,
        root,
        interface=args.interface,
        channel=args.channel,
        mode=settings["mode"],
        manual_reset=bool(settings["manual_reset"]),
        seed=int(settings["seed"]),
        first_index=len(history),
        signals=signals,
    )
    bar = tqdm(
        total=budget.max_resets,
        initial=len(history),
        unit="reset",
        disable=args.quiet,
        file=sys.stderr,
        leave=True,
    )

    def on_episode(rec: RecordedEpisode) -> None:
        with signals.bookkeeping():
            index = len(lf.episodes)
            folder = rig.episode_folder(index, rec.kind)
            lf.episodes.append(_episode_row(index, rec, folder, root, rig.last_refusals))
            lf.write()
        bar.update(1)
        bar.set_postfix(
            it=rec.iteration,
            kind=rec.kind[:4],
            steps=rec.result.steps,
            rig_s=f"{sum(e['rig_seconds'] for e in lf.episodes):.0f}",
        )

    def on_iteration(row: dict[str, Any], best: Any) -> None:
        with signals.bookkeeping():
            lf.iterations.append(row)
            if row["best_iteration"] != lf.best_iteration and best is not None:
                best.save(root / BEST)
            lf.best_iteration = row["best_iteration"]
            lf.write()

    exit_code = 1
    result = None
    error: BaseException | None = None
    signals.install()
    try:
        outcome = learn(
            rig,
            learner,
            budget,
            period=task.period,
            history=history,
            rows=lf.iterations,
            on_episode=on_episode,
            on_iteration=on_iteration,
        )
        signals.check()  # one that came during the last training: the run was interrupted
        result = outcome
    except Stopped as exc:
        with signals.bookkeeping():
            lf.status = "interrupted" if exc.exit_code in (130, 143) else "stopped"
            lf.write(stop_reason=str(exc))
        exit_code = exc.exit_code
        say(f"hil learn: {exc}; the run folder {root} can be resumed")
    except Exception as exc:  # the rig may have moved: say what was done, then the error
        error = exc
        lf.status = "error"
        lf.write(stop_reason=f"{type(exc).__name__}: {exc}")
        exit_code = 2
    finally:
        signals.restore()
        bar.close()
    if result is not None:
        lf.status = "goal" if result.goal_reached else f"budget ({result.stopped})"
        lf.best_iteration = result.best_iteration
        exit_code = 0 if result.goal_reached else 1
    best_path = root / BEST
    wrote = None
    if best_path.is_file():
        _copy_atomic(best_path, Path(args.out))
        wrote = str(args.out)
    lf.write()
    last = lf.iterations[-1]["evaluation"] if lf.iterations else None
    line = {
        "task": task.name,
        "resets": len(lf.episodes),
        "rig_seconds": round(sum(e["rig_seconds"] for e in lf.episodes), 3),
        "cycles": int(sum(e["cycles"] for e in lf.episodes)),
        "samples": int(sum(e["samples"] for e in lf.episodes)),
        "iterations": len(lf.iterations),
        "goal_reached": lf.status == "goal",
        "status": lf.status,
        "best_iteration": lf.best_iteration,
        "policy": wrote,
        "last_evaluation": last,
        "record": str(root),
        "exit_code": exit_code,
    }
    print(json.dumps(line), flush=True)
    if error is not None:
        raise error
    return exit_code


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "learn",
        help="learn a policy on the rig: episodes, retraining, evaluation, until the goal",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
    )
    from hil.run import add_task_option

    add_task_option(p)
    add_bus_options(p)
    p.add_argument(
        "--mode",
        choices=("realtime", "lockstep"),
        default="realtime",
        help="realtime (a rig) or lockstep (the emulator, one period per Sync) [realtime]",
    )
    p.add_argument(
        "--manual-reset",
        action="store_true",
        help="a real rig: before each episode send the stop command and wait for the "
        "operator to set the start and press Enter; a start outside the task's person-like "
        "box, or still moving, is refused and asked for again (docs/learn.md)",
    )
    p.add_argument(
        "--max-resets",
        type=int,
        help="budget: episodes (each one reset), evaluations included ["
        + ", ".join(f"{t.name} {t.learn_max_resets}" for t in TASKS.values())
        + "]",
    )
    p.add_argument(
        "--max-minutes",
        type=float,
        help="budget: rig time in minutes (cycles x period) ["
        + ", ".join(f"{t.name} {t.learn_max_minutes:g}" for t in TASKS.values())
        + "]",
    )
    p.add_argument(
        "--goal-cycles",
        type=int,
        help="cart-pole goal: an evaluation that stays inside |theta| <= pi/15, |x| <= 0.4 m "
        "for this many cycles [2000]",
    )
    from crpi.train import METHODS

    p.add_argument(
        "--method",
        choices=tuple(METHODS),
        help="the crpi.train method of every fit [crpi-kmeans]",
    )
    p.add_argument(
        "--strategy",
        type=strategy_name,
        choices=tuple(STRATEGIES),
        help="how episodes and retraining alternate (docs/learn.md): task = the task's own "
        "learner (Task.learner_entry); plain = explore with the current policy plus random "
        "actions, retrain on the rig's samples alone (any task); dyna is another name for "
        f"task [{DEFAULT_STRATEGY}]",
    )
    p.add_argument("--seed", type=int, help="seed of the learner (and of the drawn starts) [0]")
    p.add_argument("--record", help="the run folder [logs/<time>-<task>-learn/]")
    p.add_argument(
        "--resume",
        metavar="DIR",
        help="continue a stopped run from its folder (its settings; a larger budget may be given)",
    )
    p.add_argument("--out", required=True, metavar="POLICY.npz", help="where the policy goes")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
