"""Ctrl-C during `fbfm eval`, as a user sends it to the process: honoured at once (even during an XLA
compile), one line naming what is saved, exit 130, and a store that the same command resumes."""

import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import time

import pytest

from tests.helpers import save_random_checkpoint

REPO = pathlib.Path(__file__).resolve().parents[1]
LINE = re.compile(r"interrupted: (\d+) of (\d+) episode runs saved under (\S+); run the same command to resume")


def _command(ckpts, out, methods=("none", "fbfm"), **flags):
    args = dict(episodes=12, batch=1, num_steps=4, action_steps=4, name="cc") | flags
    argv = [sys.executable, "-m", "fbfm_jax.apps.cli", "eval", "--checkpoints", str(ckpts), "--out", str(out),
            "--methods", *methods]
    for k, v in args.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return argv


def _env():
    return dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")


def _as_from_a_terminal():
    # A user's Ctrl-C reaches a process whose SIGINT is at its default; pytest-xdist's workers ignore SIGINT,
    # and an ignored SIGINT is inherited (Python then installs no KeyboardInterrupt handler at all).
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _interrupt(proc, when, timeout=600):
    """Waits until `when()` holds, sends SIGINT; returns (seconds to exit, exit code, stderr)."""
    t0 = time.time()
    while not when():
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout
        time.sleep(0.05)
    sent = time.time()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    return time.time() - sent, proc.returncode, err


@pytest.mark.slow
def test_ctrl_c_saves_finished_chunks_and_the_same_command_resumes(tmp_path):
    ckpts = tmp_path / "ckpts"
    save_random_checkpoint(ckpts, "push", "joint")
    out = tmp_path / "out"
    store = out / "cc"
    # 72 runs in 8 chunks of 3 methods x 3 episodes: the interrupt lands mid-run. A chunk is a batch of 9 on
    # push/joint at K = 4, the program of the small evaluation of tests/helpers.eval_config, which test_apps.py and
    # test_apps_sweep.py (ranked first, tests/conftest.py) compile: in a whole run the cache holds it already.
    argv = _command(ckpts, out, methods=("none", "rtc", "fbfm"), episodes=24, batch=3)
    per_chunk = 3 * 3
    proc = subprocess.Popen(argv, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_as_from_a_terminal)
    took, rc, err = _interrupt(proc, lambda: len(list(store.glob("*.npz"))) >= 2)
    assert rc == 130 and took < 3.0, (rc, took, err)
    assert "Traceback" not in err
    (line,) = [ln for ln in err.splitlines() if ln.startswith("interrupted")]
    saved, total, where = LINE.fullmatch(line).groups()
    assert int(total) == 72 and where == str(store)
    chunks = list(store.glob("*.npz"))
    assert 2 * per_chunk <= int(saved) <= per_chunk * len(chunks)  # three methods per chunk; none half-written
    done = subprocess.run(argv, env=_env(), capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    assert f"resuming: {per_chunk * len(chunks)} of 72 episode runs read back" in done.stderr
    record = json.loads((out / "cc.json").read_text())
    assert sum(c["reused_episodes"] for c in record["cells"].values()) == per_chunk * len(chunks)
    assert [r["episodes"] for r in record["rows"]] == [24, 24, 24]
    assert record["runs"][-1]["reused_episode_runs"] == per_chunk * len(chunks)


@pytest.mark.slow
def test_ctrl_c_during_a_compile_is_honoured_within_two_seconds(tmp_path):
    ckpts = tmp_path / "ckpts"
    save_random_checkpoint(ckpts, "push", "joint")
    out = tmp_path / "out"
    # A program no other test compiles (3 solver steps), with the cache off: the compile is really running.
    env = _env() | {"FBFM_JAX_CACHE": "off", "JAX_COMPILATION_CACHE_DIR": ""}
    proc = subprocess.Popen(_command(ckpts, out, num_steps=3), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_as_from_a_terminal)
    seen = []

    def compiling():
        line = proc.stderr.readline()
        seen.append(line)
        return line.startswith("compiling push/joint")

    took, rc, err = _interrupt(proc, compiling)
    err = "".join(seen) + err
    assert rc == 130 and took < 2.0, (rc, took, err)
    assert "interrupted: 0 of 24 episode runs saved under" in err and "Traceback" not in err
    assert json.loads((out / "cc" / "config.json").read_text())["num_steps"] == 3  # the store is valid
