"""`fbfm compare`: pairing of two eval stores and the exact McNemar test on their outcomes."""

import json

import numpy as np
import pytest

from fbfm_jax import stats
from fbfm_jax.apps import cli, compare
from fbfm_jax.apps import eval as ev


def _store(root, name, success_by_method, *, seed=0, disturb="off", chunk=4, episodes=None):
    """An eval store of cell push/joint: one group of methods, chunks of `chunk` episodes."""
    d = root / name
    d.mkdir()
    methods = list(success_by_method)
    n = len(next(iter(success_by_method.values())))
    ev.config_path(d).write_text(json.dumps({"tasks": ["push"], "archs": ["joint"], "methods": methods,
                                               "seed": seed, "episodes": episodes or n, "disturb": disturb,
                                               "batch": chunk}))
    for start in range(0, n, chunk):
        arrays = {f"{m}/success": np.asarray(s[start:start + chunk], bool) for m, s in success_by_method.items()}
        np.savez(ev.chunk_path(d, "push", "joint", methods, start), **arrays)
    return d


def test_pairs_episodes_in_order_and_matches_mcnemar(tmp_path):
    rng = np.random.default_rng(0)
    a, b = rng.random(10) < 0.4, rng.random(10) < 0.7
    sa = _store(tmp_path, "a", {"sync": a, "none": ~a})
    sb = _store(tmp_path, "b", {"sync": b})
    np.testing.assert_array_equal(compare.load_outcomes(sa, "push/joint", "sync"), a)
    r = compare.compare(compare.CompareConfig(a=str(sa), b=str(sb)))
    p, b_only, a_only = stats.mcnemar_exact(a, b)
    assert (r["a"]["successes"], r["b"]["successes"]) == (int(a.sum()), int(b.sum()))
    assert (r["b_only"], r["a_only"], r["p_value"]) == (b_only, a_only, p)
    assert r["difference"] == pytest.approx(b.mean() - a.mean())
    # A method of one store against another method of the other.
    r2 = compare.compare(compare.CompareConfig(a=str(sa), b=str(sa), method="sync", method_b="none"))
    assert r2["b_only"] + r2["a_only"] == 10 and r2["episodes"] == 10


def test_refuses_stores_that_do_not_pair_or_are_incomplete(tmp_path):
    s = np.array([True, False, True, True])
    base = _store(tmp_path, "base", {"sync": s})
    other_seed = _store(tmp_path, "seed1", {"sync": s}, seed=1)
    disturbed = _store(tmp_path, "dist", {"sync": s}, disturb="default")
    partial = _store(tmp_path, "partial", {"sync": s}, episodes=8)
    with pytest.raises(ValueError, match="seed"):
        compare.compare(compare.CompareConfig(a=str(base), b=str(other_seed)))
    with pytest.raises(ValueError, match="disturb"):
        compare.compare(compare.CompareConfig(a=str(base), b=str(disturbed)))
    with pytest.raises(ValueError, match="incomplete"):
        compare.load_outcomes(partial, "push/joint", "sync")
    with pytest.raises(ValueError, match="no results of method 'fbfm'"):
        compare.load_outcomes(base, "push/joint", "fbfm")
    with pytest.raises(ValueError, match="no cell 'ball_stop/joint'"):
        compare.load_outcomes(base, "ball_stop/joint", "sync")
    with pytest.raises(ValueError, match="not an `fbfm eval` store"):
        compare.load_outcomes(tmp_path, "push/joint", "sync")
    with pytest.raises(ValueError, match="--cell: TASK/ARCH"):
        compare.CompareConfig(a="x", b="y", cell="push")


def test_cli_prints_the_test(tmp_path, capsys):
    a = _store(tmp_path, "a", {"sync": np.array([True, False, False, False])})
    b = _store(tmp_path, "b", {"sync": np.array([True, True, True, False])})
    assert cli.main(["compare", "--a", str(a), "--b", str(b)]) == 0
    out = capsys.readouterr().out
    assert "1/4 = 0.250" in out and "3/4 = 0.750" in out and "only B solved 2, only A solved 0" in out
    assert cli.main(["compare", "--a", str(a), "--b", str(b), "--cell", "push"]) == 2
