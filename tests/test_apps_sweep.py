"""End-to-end tests of `fbfm sweep` and `fbfm predict` on tiny CPU checkpoints (`fbfm eval`: test_apps.py).

The checkpoints are untrained tiny models with random output heads: these
tests check the commands' behaviour and their agreement with `fbfm eval`, not
numbers.
"""

import dataclasses
import pathlib

import numpy as np
import pytest

from fbfm_jax.apps import eval as ev
from fbfm_jax.apps import predict, sweep, wiring
from tests.helpers import app_checkpoints, eval_config


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    return app_checkpoints(tmp_path_factory.mktemp("ckpts"))


_cfg = eval_config


def _stored(directory: pathlib.Path, pattern: str, prefix: str = "") -> dict:
    """The per-episode arrays of the one stored `.npz` matching `pattern` under `directory`, `prefix` taken off."""
    (path,) = directory.glob(pattern)
    with np.load(path) as loaded:
        return {k[len(prefix):]: loaded[k] for k in loaded.files}


def test_sweep_checks_the_protocols_it_runs(ckpts):
    """A swept delay runs with s = max(--execution, delay): those pairs pass the check, a delay past H / 2
    does not."""
    cell = wiring.load_cell("push", "joint", checkpoints=ckpts)
    grid = sweep.parse_values("delay", ("0", "2", "8"))
    cfg = sweep.SweepConfig(param="delay", values=("0", "2", "8"), execution=4, checkpoints=str(ckpts))
    assert sweep.protocols(cfg, grid) == [(0, 4), (2, 4), (8, 8)]
    assert sweep.protocols(dataclasses.replace(cfg, execution=0), grid) == [(0, 0), (2, 0), (8, 0)]
    assert sweep.protocols(dataclasses.replace(cfg, param="kp", values=("1",)), []) == [(8, 4)]
    ev.check_protocol(cell, sweep.protocols(cfg, grid))
    ev.check_protocol(cell, [(8, 8), (0, 16), (3, 13)])
    for bad in [(9, 0), (4, 13), (0, 17), (2, 1)]:
        with pytest.raises(ValueError, match="an integer in"):
            ev.check_protocol(cell, [bad])


def test_sweep_equals_separate_evaluations_and_compiles_once(ckpts, tmp_path):
    cfg = sweep.SweepConfig(task="push", arch="joint", param="kp", values=("0.1", "1", "10"), episodes=3, num_steps=4,
                            checkpoints=str(ckpts), out=str(tmp_path), progress=False)
    record = sweep.run(cfg)
    assert record["compiles"] == 1 and record["attention"] in ("tokens", "heads")  # the backend's layout
    by_value = {r["label"]: r for r in record["rows"]}
    for kp in ("0.1", "10"):  # the two ends: each labelled row is its own value's evaluation
        single = ev.run(_cfg(ckpts, tmp_path / f"e{kp}", methods=("fbfm",), kp=float(kp), num_steps=4))
        (row,) = single["rows"]
        for field in ("successes", "max_action_norm", "correction_z", "correction_a", "state_error"):
            np.testing.assert_allclose(by_value[kp][field], row[field], rtol=1e-4, atol=1e-6)


def test_encoder_stride_sweep_and_flag(ckpts, tmp_path):
    """`--param encoder_stride` sweeps the rolling target's e in one compile (a traced field): e = 4, the
    tiny models' slot span, installs each one-state slot exactly when e = 0 does (bitwise the same episodes),
    e = 2 refreshes slots half-way through their span (other corrections), and `fbfm eval --encoder-stride 2`
    runs that same program."""
    cfg = sweep.SweepConfig(task="push", arch="joint", param="encoder_stride", values=("0", "2", "4"), episodes=3,
                            num_steps=4, checkpoints=str(ckpts), out=str(tmp_path), progress=False)
    record = sweep.run(cfg)
    assert record["compiles"] == 1
    rows = {r["label"]: r for r in record["rows"]}
    fields = ("successes", "max_action_norm", "correction_z", "correction_a", "state_error", "mean_length")
    assert [rows["4"][f] for f in fields] == [rows["0"][f] for f in fields]
    assert rows["2"]["correction_z"] != rows["0"]["correction_z"]
    (row,) = ev.run(_cfg(ckpts, tmp_path / "e2", methods=("fbfm",), encoder_stride=2))["rows"]
    for field in fields:
        np.testing.assert_allclose(rows["2"][field], row[field], rtol=1e-4, atol=1e-6)


def test_bisection_follows_the_papers_order():
    # Scores of the paper's screening (App. E): the proposals must be its geometric midpoints.
    table = {0.001: 0.55, 1.0: 0.65, 100.0: 0.0, 0.0316228: 0.8, 0.177828: 0.6, 0.0749894: 0.7, 0.0486968: 0.8}

    def score(points):
        return {lab: next(s for k, s in table.items() if abs(np.log(k / v)) < 1e-4) for lab, v in points}

    got = [v for _, v in sweep.bisection(1e-3, 1e2, 4, score)]
    np.testing.assert_allclose(got, [0.001, 1.0, 100.0, 0.0316228, 0.177828, 0.0749894, 0.0486968], rtol=1e-5)


def test_predict_full_coverage_beats_open_loop(ckpts, tmp_path):
    cfg = predict.PredictConfig(episodes=4, coverage=(0, 5, 10), launch=20, num_steps=8, checkpoints=str(ckpts),
                                out=str(tmp_path), progress=False)
    record = predict.run(cfg)
    err = {r["coverage_slots"]: r["mean_error_cm"] for r in record["rows"]}
    assert err[10] < 0.5 * err[0]
    assert (tmp_path / "predict.png").is_file() and (tmp_path / "predict_strip.png").is_file()


def test_pid_and_safeguard_flags_sweep_in_one_compile_and_match_eval(ckpts, tmp_path):
    """`--param ki` sweeps the integral gain in one compile (a traced field); the row at ki = 0.5 is `fbfm eval
    --ki 0.5`; a trust-region eval records its safeguard in the config and only then keys its store by it."""
    from fbfm_jax.apps import store

    cfg = sweep.SweepConfig(task="push", arch="joint", param="ki", values=("0", "0.5"), episodes=3, num_steps=4,
                            checkpoints=str(ckpts), out=str(tmp_path), progress=False)
    record = sweep.run(cfg)
    assert record["compiles"] == 1 and [r["label"] for r in record["rows"]] == ["0", "0.5"]
    # `fbfm eval --ki 0.5` on 6 episodes: its first 3 are the sweep's (the same keys), and its batch of 6 is the
    # sweep's 2 values x 3 episodes, so it runs the sweep's program (no second compile). Each of the 3 episodes
    # is the sweep's row at ki = 0.5, metric by metric (the row's numbers are these episodes' means and maxima).
    ev.run(_cfg(ckpts, tmp_path / "ki", methods=("fbfm",), ki=0.5, num_steps=4, episodes=6))
    ours, theirs = _stored(tmp_path / "sweep", "v_0.5.npz"), _stored(tmp_path / "ki" / "eval", "*_fbfm_*.npz", "fbfm/")
    assert ours.keys() == theirs.keys() and all(v.shape[0] == 6 for v in theirs.values())
    for field in ours:
        if np.issubdtype(ours[field].dtype, np.floating):
            np.testing.assert_allclose(ours[field], theirs[field][:3], rtol=1e-4, atol=1e-6, err_msg=field)
        else:
            np.testing.assert_array_equal(ours[field], theirs[field][:3], err_msg=field)
    row = record["rows"][1]
    assert row["successes"] == int(np.sum(theirs["success"][:3]))
    np.testing.assert_allclose(row["max_action_norm"], np.max(theirs["max_action_norm"][:3]), rtol=1e-4)
    for field in ("correction_z", "correction_a", "state_error"):
        np.testing.assert_allclose(row[field], np.mean(theirs[field][:3]), rtol=1e-4, atol=1e-6, err_msg=field)
    guarded = _cfg(ckpts, tmp_path / "tr", methods=("fbfm",), safeguard="trust_region", rho=0.5)
    key = store.resume_key(guarded)
    assert key["safeguard"] == "trust_region" and key["rho"] == 0.5
    assert "safeguard" not in store.resume_key(_cfg(ckpts, tmp_path / "plain"))  # older stores resume
    with pytest.raises(ValueError, match="--clip: a finite number > 0 with --safeguard clip; got 0.0"):
        _cfg(ckpts, tmp_path / "c", safeguard="clip")
    with pytest.raises(ValueError, match="--param: rho only with a --safeguard that includes trust_region"):
        sweep.SweepConfig(task="push", arch="joint", param="rho", values=("1",), checkpoints=str(ckpts))
    with pytest.raises(ValueError, match="--values: finite numbers >= 0 for ki; got -1"):
        sweep.SweepConfig(task="push", arch="joint", param="ki", values=("-1",), checkpoints=str(ckpts))


def test_temperature_sweeps_in_one_compile_matches_eval_and_keys_the_store_off_one(ckpts, tmp_path):
    """`--param temperature` is one compile; its row at T = 1 is the plain `fbfm eval`, its row at T = 0.5 is
    `fbfm eval --temperature 0.5`, which differs from T = 1; a store is keyed by T only off 1 (older stores
    resume)."""
    from fbfm_jax.apps import store

    # Three values x 3 episodes: the batch of 9 of the kp sweep above, whose program this one is (the method and
    # the swept value are rollout parameters), so a run of the whole file compiles it once.
    cfg = sweep.SweepConfig(task="push", arch="joint", method="none", param="temperature", values=("0.5", "1", "0"),
                            episodes=3, num_steps=4, checkpoints=str(ckpts), out=str(tmp_path), progress=False)
    record = sweep.run(cfg)
    assert record["compiles"] == 1 and [(r["param"], r["value"]) for r in record["rows"]] == [
        ("temperature", 0.5), ("temperature", 1.0), ("temperature", 0.0)]
    fields = ("successes", "max_action_norm", "state_error", "mean_length")
    (plain,) = ev.run(_cfg(ckpts, tmp_path / "t1", methods=("none",), num_steps=4))["rows"]
    (half,) = ev.run(_cfg(ckpts, tmp_path / "t05", methods=("none",), num_steps=4, temperature=0.5))["rows"]
    for field in fields:
        np.testing.assert_allclose(record["rows"][0][field], half[field], rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(record["rows"][1][field], plain[field], rtol=1e-4, atol=1e-6)
    assert half["max_action_norm"] != plain["max_action_norm"]
    assert "temperature" not in store.resume_key(_cfg(ckpts, tmp_path / "plain"))
    assert store.resume_key(_cfg(ckpts, tmp_path / "cold", temperature=0.0))["temperature"] == 0.0


def test_num_steps_sweep_is_one_compile_per_k_and_each_row_is_the_eval_at_k(ckpts, tmp_path, monkeypatch):
    """`--param num_steps` compiles one program per distinct K (a static shape; values of one K share it), and
    the row at K is `fbfm eval --num-steps K` on the same episodes: the same program on the same keys, so every
    per-episode metric is bitwise the same. A rerun reads every row back from the store."""
    cfg = sweep.SweepConfig(task="push", arch="joint", param="num_steps", values=("4", "2"), episodes=3,
                            checkpoints=str(ckpts), out=str(tmp_path), progress=False)
    record = sweep.run(cfg)
    assert record["compiles"] == 2
    assert [(r["param"], r["label"], r["value"]) for r in record["rows"]] == [("num_steps", "4", 4),
                                                                             ("num_steps", "2", 2)]
    assert all(type(r["value"]) is int for r in record["rows"]) and "action_steps" not in record["rows"][0]
    assert (tmp_path / "sweep.png").is_file() and (tmp_path / "sweep.csv").is_file()
    # The second row, K = 2 (its batch follows the K = 4 one in the same run; one eval keeps the test fast).
    single = ev.run(_cfg(ckpts, tmp_path / "eval2", methods=("fbfm",), num_steps=2))
    ours, theirs = _stored(tmp_path / "sweep", "v_2.npz"), _stored(tmp_path / "eval2" / "eval", "*_fbfm_*.npz", "fbfm/")
    assert ours.keys() == theirs.keys()
    for field in ours:
        np.testing.assert_array_equal(ours[field], theirs[field], err_msg=field)
    assert record["rows"][1]["successes"] == single["rows"][0]["successes"]
    # The two step counts are different solves (else the sweep would show nothing).
    assert record["rows"][0]["correction_z"] != record["rows"][1]["correction_z"]

    def refuse(*args, **kwargs):
        raise AssertionError("a stored row was recomputed")

    monkeypatch.setattr(ev.Runner, "__call__", refuse)
    again = sweep.run(cfg)
    assert again["rows"] == record["rows"] and again["compiles"] == 0


def test_num_steps_sets_both_stagewise_flows_unless_action_steps_is_fixed(ckpts):
    """The rule of `sweep.steps`: a swept K is the state flow's and, at --action-steps 0 (the sweep's default),
    the action flow's too; a fixed --action-steps keeps the action flow's; the other params run fbfm eval's
    steps (--action-steps 0 is its 10), and their stores are keyed as before 0 existed."""
    from fbfm_jax.apps import store

    base = dict(task="push", arch="stagewise", param="num_steps", values=("2", "6", "6.0"), checkpoints=str(ckpts))
    follow = sweep.SweepConfig(**base)
    fixed = sweep.SweepConfig(**base, action_steps=3)
    grid = sweep.parse_values("num_steps", follow.values)
    # "6" and "6.0" are one shape: one group, one batch, one compile.
    assert sweep.by_steps(follow, grid) == [((2, 2), [("2", 2.0)]), ((6, 6), [("6", 6.0), ("6.0", 6.0)])]
    assert [k for k, _ in sweep.by_steps(fixed, grid)] == [(2, 3), (6, 3)]
    cell = wiring.load_cell("push", "stagewise", checkpoints=ckpts)
    assert {"num_steps": 6, "action_steps": 3}.items() <= sweep._row_params(fixed, cell, 6.0)[1].items()
    kp = sweep.SweepConfig(task="push", arch="stagewise", param="kp", values=("1",), num_steps=4,
                           checkpoints=str(ckpts))
    assert sweep.steps(kp, 1.0) == (4, 10) and sweep.steps(dataclasses.replace(kp, action_steps=5)) == (4, 5)
    assert store.resume_key(kp) == store.resume_key(dataclasses.replace(kp, action_steps=10))
    assert store.resume_key(follow) != store.resume_key(dataclasses.replace(follow, action_steps=10))
    with pytest.raises(ValueError, match=r"^--action-steps: an integer in \[1, 1000\]; got 0$"):
        _cfg(ckpts, "unused", action_steps=0)  # 0 is the sweep's alone: fbfm eval always names its steps


@pytest.mark.slow
def test_stagewise_num_steps_sweep_rows_are_evals_with_both_or_fixed_action_steps(ckpts, tmp_path):
    """Stage-wise, the row at K is `fbfm eval --num-steps K --action-steps K` at the sweep's default: bitwise, the
    same program on the same keys (a fixed --action-steps A reaches the spec as A: the rule's test above)."""
    common = dict(task="push", arch="stagewise", param="num_steps", values=("2",), episodes=2,
                  checkpoints=str(ckpts), progress=False)
    for name, action_steps, expect in (("follow", 0, 2),):
        record = sweep.run(sweep.SweepConfig(**common, action_steps=action_steps, out=str(tmp_path / name)))
        (row,) = record["rows"]
        assert (row["value"], row["action_steps"]) == (2, expect)
        single = ev.run(_cfg(ckpts, tmp_path / f"eval_{name}", archs=("stagewise",), methods=("fbfm",), episodes=2,
                             num_steps=2, action_steps=expect))
        ours = _stored(tmp_path / name / "sweep", "v_2.npz")
        theirs = _stored(tmp_path / f"eval_{name}" / "eval", "*_fbfm_*.npz", "fbfm/")
        for field in ours:
            np.testing.assert_array_equal(ours[field], theirs[field], err_msg=f"{name}: {field}")
        assert row["successes"] == single["rows"][0]["successes"]
