"""Sharded rollouts over 4 forced host devices equal the unsharded ones; so do two joined processes."""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    """
    import json, sys, tempfile
    import jax, jax.numpy as jnp, numpy as np
    from fbfm_jax.apps import eval as ev, sharding, wiring
    from fbfm_jax.apps import methods as M
    from tests.helpers import save_random_checkpoint

    d = tempfile.mkdtemp()
    save_random_checkpoint(d, "push", "joint")
    # The cell and rows of `fbfm eval ARGV` below: its one-process run over 4 devices then reuses this
    # program from the persistent compilation cache.
    cfg = ev.EvalConfig(tasks=("push",), methods=("rtc", "fbfm"), episodes=3, num_steps=3, checkpoints=d)
    cell = ev.load_eval_cell(cfg, "push", "joint")
    rows = [M.method_params(m, 16, delay=cfg.delay, execution=cfg.s, kp=cfg.kp, p_z=1.0, p_a=cfg.p_a, beta=cfg.beta)
            for m in cfg.methods]
    keys = ev.episode_keys(cfg.seed, "push", cfg.episodes)  # 2 x 3 = 6 episodes: padded to 8 over 4 devices
    four = ev.Runner(cell, mesh=sharding.mesh(jax.devices()))(rows, keys)
    one = ev.Runner(cell, mesh=sharding.mesh(jax.devices()[:1]))(rows, keys)
    diffs = {f: max(float(np.max(np.abs(np.asarray(a[f], float) - np.asarray(b[f], float))
                               / np.maximum(1.0, np.abs(np.asarray(b[f], float))))) for a, b in zip(four, one))
             for f in four[0]}
    params = jax.tree.map(lambda *x: jnp.repeat(jnp.stack(x), 4, 0), *rows)
    fn = sharding.jit_sharded(wiring.program(cell), sharding.mesh())
    out = fn(cell.ckpt.params, params, jnp.tile(ev.episode_keys(0, "push", 4), (2, 1)))
    shards = [s.data.shape[0] for s in out.success.addressable_shards]
    print(json.dumps({"devices": jax.device_count(), "diffs": diffs, "shards": shards,
                      "device_set": len(out.success.sharding.device_set)}))
    """
)


def _flags(devices: int) -> str:
    """XLA_FLAGS of a subprocess with `devices` CPU devices, keeping the session's own (tests/conftest.py)."""
    return f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()


@pytest.mark.slow
def test_sharded_equals_unsharded_and_splits_the_batch():
    root = pathlib.Path(__file__).resolve().parents[1]
    env = dict(os.environ, XLA_FLAGS=_flags(4), JAX_PLATFORMS="cpu",
               PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, cwd=root, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["devices"] == 4 and result["device_set"] == 4
    assert result["shards"] == [2, 2, 2, 2]  # 8 episodes split over the 4 devices
    # Same episodes on 1 or 4 devices: identical outcomes, other metrics equal to float32 rounding
    # (a per-device batch of 2 instead of 8 vectorises differently): relative difference <= 1e-5.
    assert result["diffs"]["success"] == 0.0 and result["diffs"]["length"] == 0.0
    for field, diff in result["diffs"].items():
        assert diff <= 1e-5, (field, diff)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _eval_processes(root, argv, n, devices_each, logs, timeout=600):
    """`fbfm eval ARGV` as n processes joined by FBFM_COORDINATOR, each with `devices_each` CPU devices;
    returns each process's stdout. Output goes to files (a full pipe would stall a process)."""
    port = _free_port()
    procs, files = [], []
    for i in range(n):
        env = dict(os.environ, XLA_FLAGS=_flags(devices_each),
                   JAX_PLATFORMS="cpu", PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        if n > 1:
            env |= {"FBFM_COORDINATOR": f"localhost:{port}", "FBFM_NUM_PROCESSES": str(n), "FBFM_PROCESS_ID": str(i)}
        out, err = (open(logs / f"{logs.name}_{i}.{k}", "w+") for k in ("out", "err"))
        files.append((out, err))
        procs.append(subprocess.Popen([sys.executable, "-m", "fbfm_jax.apps.cli", "eval", *argv], env=env, cwd=root,
                                      stdout=out, stderr=err, text=True))
    texts = []
    for p, (out, err) in zip(procs, files, strict=True):
        p.wait(timeout=timeout)
        out.seek(0), err.seek(0)
        texts.append(out.read())
        message = err.read()[-3000:]
        out.close(), err.close()
        assert p.returncode == 0, message
    return texts


@pytest.mark.slow
def test_two_processes_run_one_evaluation_equal_to_one_process(tmp_path):
    """Two processes of 2 devices each (the multi-host path on one machine): one program over the 4
    devices, one result store written by process 0, equal to a single-process run over 4 devices (which
    the test above shows equal to one device); a rerun resumes on both processes (no compile)."""
    import numpy as np

    from tests.helpers import save_random_checkpoint

    root = pathlib.Path(__file__).resolve().parents[1]
    save_random_checkpoint(tmp_path / "ck", "push", "joint")
    argv = ["--tasks", "push", "--methods", "rtc", "fbfm", "--episodes", "3", "--num-steps", "3",
            "--checkpoints", str(tmp_path / "ck"), "--no-progress", "--name", "mh"]
    logs = [tmp_path / name for name in ("two", "one", "again")]
    for d in logs:
        d.mkdir()
    two = _eval_processes(root, argv + ["--out", str(tmp_path / "two")], 2, 2, logs[0])
    one = _eval_processes(root, argv + ["--out", str(tmp_path / "one")], 1, 4, logs[1])
    assert "success %" in two[0] and "wrote" in two[0] and "wrote" in one[0]
    assert "success %" not in two[1] and "wrote" not in two[1]  # process 1 prints no table and writes nothing
    rec2, rec1 = (json.loads((tmp_path / d / "mh.json").read_text()) for d in ("two", "one"))
    assert rec2["provenance"]["device"].endswith("x4") and rec1["provenance"]["device"].endswith("x4")
    assert rec2["provenance"]["processes"] == 2 and rec1["provenance"]["processes"] == 1
    (chunk2,), (chunk1,) = (sorted((tmp_path / d / "mh").glob("*.npz")) for d in ("two", "one"))
    a, b = np.load(chunk2), np.load(chunk1)
    assert sorted(a.files) == sorted(b.files)
    for f in a.files:  # 6 episodes padded to 8 over 4 devices, of 2 processes and of 1
        if f.endswith(("/success", "/length")):
            np.testing.assert_array_equal(a[f], b[f], err_msg=f)
        else:
            np.testing.assert_allclose(a[f], b[f], rtol=1e-5, atol=1e-6, err_msg=f)
    again = _eval_processes(root, argv + ["--out", str(tmp_path / "two")], 2, 2, logs[2])
    rec = json.loads((tmp_path / "two" / "mh.json").read_text())
    # The store reports what it read back: nothing on the first run, every run of the 2 methods x 3 episodes on
    # the rerun, which then ran no episode; process 1 still writes nothing.
    assert rec2["cells"]["push/joint"]["reused_episodes"] == 0 and rec1["cells"]["push/joint"]["reused_episodes"] == 0
    assert rec["cells"]["push/joint"]["reused_episodes"] == 2 * 3 and "wrote" not in again[1]
    assert "resumed: 6 of 6 episode runs" in again[0]
    assert [r["successes"] for r in rec["rows"]] == [r["successes"] for r in rec2["rows"]]


def test_multi_process_environment_is_validated_before_joining():
    from fbfm_jax.apps import sharding

    assert sharding.initialize_from_env({}) is False  # one process: nothing to join
    assert sharding.initialize_from_env({"FBFM_DISTRIBUTED": "0"}) is False
    with pytest.raises(ValueError, match=r"FBFM_PROCESS_ID in \[0, 2\); got 2, 2"):
        sharding.initialize_from_env({"FBFM_COORDINATOR": "h:1", "FBFM_NUM_PROCESSES": "2", "FBFM_PROCESS_ID": "2"})
    with pytest.raises(ValueError, match="FBFM_NUM_PROCESSES .*an integer >= 1"):
        sharding.initialize_from_env({"FBFM_COORDINATOR": "h:1", "FBFM_PROCESS_ID": "0"})
    with pytest.raises(ValueError, match="FBFM_DISTRIBUTED must be 0 or 1"):
        sharding.initialize_from_env({"FBFM_DISTRIBUTED": "yes"})
