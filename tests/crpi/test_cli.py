"""The ``crpi`` command end to end, through real subprocesses.

Every subprocess pays the interpreter and numpy/scikit-learn start-up (about a second), so
the runs are started together, a few at a time, in module-scoped fixtures.
"""

from __future__ import annotations

import json
import sys
import zipfile
from concurrent.futures import ThreadPoolExecutor
from subprocess import CompletedProcess, run

import numpy as np
import pytest

import crpi

CLI = [sys.executable, "-m", "crpi.cli"]
TRAIN_METHODS = ["crpi-kmeans", "lspi-rbf"]
TRAIN_KEYS = {
    "method",
    "samples",
    "subset_size",
    "features",
    "lspi_iterations",
    "converged",
    "seconds",
}


def run_all(commands: dict[str, list[str]], env, cwd) -> dict[str, CompletedProcess]:
    def one(args: list[str]) -> CompletedProcess:
        return run([*CLI, *args], capture_output=True, text=True, env=env, cwd=cwd, timeout=120)

    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = {key: pool.submit(one, args) for key, args in commands.items()}
        return {key: f.result() for key, f in futures.items()}


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, pendulum_samples, trained_policies):
    d = tmp_path_factory.mktemp("cli")
    pendulum_samples.save(d / "samples.npz")
    (d / "garbage.npz").write_text("definitely not an npz\n")
    with open(d / "array.npy", "wb") as fh:
        np.save(fh, np.zeros((4, 2)))
    # A policy whose weights member has an invalid deflate stream.
    policy, _ = trained_policies["lspi-rbf"]
    policy.save(d / "policy.npz")
    policy.save(d / "corrupt.npz")
    with zipfile.ZipFile(d / "corrupt.npz") as zf:
        info = zf.getinfo("weights.npy")
    raw = bytearray((d / "corrupt.npz").read_bytes())
    name_len = int.from_bytes(raw[info.header_offset + 26 : info.header_offset + 28], "little")
    extra_len = int.from_bytes(raw[info.header_offset + 28 : info.header_offset + 30], "little")
    raw[info.header_offset + 30 + name_len + extra_len] = 0xFF
    (d / "corrupt.npz").write_bytes(bytes(raw))
    return d


BAD_INPUTS = {
    # id: (arguments, exits through argparse)
    "missing-samples-file": (["train", "--samples", "nope.npz", "--out", "p.npz"], False),
    "garbage-samples-file": (["train", "--samples", "garbage.npz", "--out", "p.npz"], False),
    "npy-samples-file": (["train", "--samples", "array.npy", "--out", "p.npz"], False),
    "samples-file-is-a-policy": (["train", "--samples", "policy.npz", "--out", "p.npz"], False),
    "out-folder-missing": (["train", "--samples", "samples.npz", "--out", "no/dir/p.npz"], False),
    "n-subset-too-small": (
        ["train", "--samples", "samples.npz", "--n-subset", "1", "--out", "p.npz"],
        False,
    ),
    "info-of-a-samples-file": (["info", "samples.npz"], False),
    "info-of-a-missing-file": (["info", "nope.npz"], False),
    "info-of-a-garbage-file": (["info", "garbage.npz"], False),
    "info-of-an-npy-file": (["info", "array.npy"], False),
    "info-of-a-corrupt-policy": (["info", "corrupt.npz"], False),
    "bad-method": (
        ["train", "--samples", "samples.npz", "--method", "q-learning", "--out", "p.npz"],
        True,
    ),
    "missing-out": (["train", "--samples", "samples.npz"], True),
    "bad-scale": (["train", "--samples", "samples.npz", "--scale", "a,b", "--out", "p.npz"], True),
    "negative-sigma": (
        ["train", "--samples", "samples.npz", "--sigma", "-1", "--out", "p.npz"],
        False,
    ),
    "sigma-not-a-number": (
        ["train", "--samples", "samples.npz", "--sigma", "wide", "--out", "p.npz"],
        True,
    ),
    # The log replay is hil's: crpi refuses it, naming the hil command (REFERRED below).
    "train-from-logs": (["train", "--from-logs", "run", "--out", "p.npz"], True),
    "train-samples-and-from-logs": (
        ["train", "--samples", "samples.npz", "--from-logs", "run", "--out", "p.npz"],
        True,
    ),
    "extract": (["extract", "--from-logs", "run", "--out", "s.npz"], True),
    "extract-bare": (["extract"], True),
}

#: The refusals above, with the hil command each must name.
REFERRED = {
    "train-from-logs": "`hil train --from-logs",
    "train-samples-and-from-logs": "`hil train --from-logs",
    "extract": "`hil extract --from-logs",
    "extract-bare": "`hil extract --from-logs",
}

HELP = {
    "help": ["--help"],
    "train-help": ["train", "--help"],
    "version": ["--version"],
}


@pytest.fixture(scope="module")
def runs(workdir, cli_env):
    commands = {
        f"train:{m}": [
            "train",
            "--samples",
            "samples.npz",
            "--method",
            m,
            "--seed",
            "0",
            "--out",
            f"{m}.npz",
        ]
        for m in TRAIN_METHODS
    }
    commands["train:sigma"] = [
        "train",
        "--samples",
        "samples.npz",
        "--sigma",
        "0.7",
        "--seed",
        "0",
        "--out",
        "sigma.npz",
    ]
    commands.update({key: args for key, (args, _) in BAD_INPUTS.items()})
    commands.update(HELP)
    results = run_all(commands, cli_env, workdir)
    # info needs the trained files.
    results.update(
        run_all({f"info:{m}": ["info", f"{m}.npz"] for m in TRAIN_METHODS}, cli_env, workdir)
    )
    return results


@pytest.mark.parametrize("method", TRAIN_METHODS)
def test_train_prints_one_json_line_and_writes_a_loadable_policy(
    runs, workdir, method, pendulum_samples
):
    proc = runs[f"train:{method}"]
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1
    info = json.loads(lines[0])
    assert set(info) == TRAIN_KEYS
    assert info["method"] == method
    assert info["samples"] == len(pendulum_samples)
    assert isinstance(info["converged"], bool)
    assert isinstance(info["lspi_iterations"], int) and info["lspi_iterations"] >= 1
    assert info["seconds"] >= 0
    policy = crpi.load_policy(workdir / f"{method}.npz")
    assert policy.method == method
    assert policy.weights.shape[1] == info["features"]
    if method == "lspi-rbf":
        assert info["subset_size"] is None
    else:
        assert 2 <= info["subset_size"] <= crpi.DEFAULTS["n_subset"]
    assert "Traceback" not in proc.stderr
    assert [p.name for p in workdir.iterdir() if p.name.endswith(".tmp")] == []


@pytest.mark.parametrize("method", TRAIN_METHODS)
def test_info_prints_the_policy_metadata_as_json(runs, method):
    proc = runs[f"info:{method}"]
    assert proc.returncode == 0, proc.stderr
    meta = json.loads(proc.stdout)
    assert meta["format"] == "crpi-policy"
    assert meta["format_version"] == 1
    assert meta["method"] == method
    assert meta["n_actions"] == 3 and meta["state_dim"] == 2


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_exits_2_with_a_one_line_error_and_no_traceback(runs, case):
    proc = runs[case]
    _, through_argparse = BAD_INPUTS[case]
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""
    if through_argparse:
        assert "error:" in proc.stderr
    else:
        assert proc.stderr.startswith("error:"), proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.parametrize("case", list(REFERRED))
def test_the_log_commands_are_refused_naming_the_hil_command(runs, case, workdir):
    proc = runs[case]
    prog = "crpi " + BAD_INPUTS[case][0][0]
    assert proc.stderr.startswith(f"usage: {prog}"), proc.stderr
    assert f"{prog}: error: " in proc.stderr and REFERRED[case] in proc.stderr, proc.stderr
    assert not (workdir / "p.npz").exists() and not (workdir / "s.npz").exists()


def test_help_lists_the_commands(runs):
    proc = runs["help"]
    assert proc.returncode == 0
    assert "train" in proc.stdout and "info" in proc.stdout
    assert "extract" not in proc.stdout
    usage = runs["train-help"].stdout.split("\n\n", 1)[0]
    assert usage.startswith("usage: crpi train") and "--from-logs" not in usage


def test_no_document_names_the_log_commands_of_crpi():
    """Learning from CAN logs is ``hil train --from-logs`` and ``hil extract``."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    docs = [root / "README.md", *sorted((root / "docs").glob("*.md"))]
    texts = {doc.name: " ".join(doc.read_text(encoding="utf-8").split()) for doc in docs}
    hits = [
        f"{name}: {phrase}"
        for name, text in texts.items()
        for phrase in ("crpi extract", "crpi train --from-logs")
        if phrase in text
    ]
    assert len(texts) > 5 and not hits, "\n".join(hits)


def test_train_help_lists_every_method_and_option(runs):
    proc = runs["train-help"]
    assert proc.returncode == 0
    for method in crpi.METHODS:
        assert method in proc.stdout
    for option in ("--samples", "--method", "--out", "--n-subset", "--seed", "--sigma"):
        assert option in proc.stdout
    assert "median squared distance" in " ".join(proc.stdout.split())  # --sigma default


def test_train_sigma_round_trip(runs, workdir):
    """--sigma 0.7 is the kernel width of the written policy and recorded in its params;
    without it the params record None (the median rule)."""
    proc = runs["train:sigma"]
    assert proc.returncode == 0, proc.stderr
    policy = crpi.load_policy(workdir / "sigma.npz")
    assert policy.basis.kernel.sigma == 0.7
    assert policy.params["sigma"] == 0.7
    default = crpi.load_policy(workdir / "crpi-kmeans.npz")
    assert default.params["sigma"] is None and default.basis.kernel.sigma != 0.7
    assert "sigma" in runs["negative-sigma"].stderr


def test_version(runs):
    assert runs["version"].returncode == 0
    assert runs["version"].stdout.strip() == f"crpi {crpi.__version__}"
