"""What `fbfm eval` prints (table, legend, paired tests in words, progress lines) and the files it writes
(atomically), without running a model."""

import io
import math
import pathlib

import numpy as np
import pytest

from fbfm_jax import io as fio
from fbfm_jax.apps import cli, store, summary
from fbfm_jax.apps import methods as M
from fbfm_jax.apps.runner import Progress


def _results(rng, n=40):
    def method(p):
        return {"success": rng.random(n) < p, "length": rng.integers(50, 150, n).astype(float),
                "max_action_norm": rng.random(n), "state_error": rng.random(n), "prefix_error": rng.random(n),
                "correction_z": rng.random(n), "correction_a": rng.random(n), "rejected_updates": np.zeros(n, int),
                "feedback_rejected": np.zeros(n, int), "promotion_mismatches": np.zeros(n, int)}
    return {"sync": method(0.9), "none": method(0.3), "rtc": method(0.5), "fbfm": method(0.8)}


def test_table_shows_success_in_percent_with_its_interval_and_a_legend_for_every_column():
    results = _results(np.random.default_rng(0))
    rows = summary.summarize("push", "joint", results)
    text = summary.table(rows)
    header, rule, *lines = text.splitlines()
    assert len(lines) == 4 and set(rule) <= {"-", " "}
    for line, row in zip(lines, rows, strict=True):
        pct = f"{100 * row['success']:.0f} [{100 * row['ci_low']:.0f}, {100 * row['ci_high']:.0f}]"
        assert pct in line and line.startswith("push  joint  " + row["method"])
        assert 0 <= row["ci_low"] <= row["success"] <= row["ci_high"] <= 1
    legend = summary.legend(("sync", "none", "rtc", "fbfm"))
    # every printed column but the self-explanatory three is explained, once
    for _, head, text_ in summary.COLUMNS:
        assert head in header
        if text_:
            assert legend.count(f"\n{head}: ") == 1
    for name in ("sync  no delay", "none  NONE, naive asynchronous", "rtc   RTC, real-time chunking",
                 "fbfm  FBFM, feedback flow matching"):
        assert name in legend
    assert "bid  BID, bidirectional decoding" in summary.legend(("bid",))


def test_paired_comparisons_in_words_match_the_counts():
    results = _results(np.random.default_rng(1))
    rows = summary.summarize("push", "joint", results)
    said = summary.comparisons(rows)
    assert len(said) == 2  # FBFM vs RTC and vs NONE
    fbfm, rtc = results["fbfm"]["success"], results["rtc"]["success"]
    only_f, only_r = int(np.sum(fbfm & ~rtc)), int(np.sum(rtc & ~fbfm))
    points = 100 * (fbfm.mean() - rtc.mean())
    assert said[0].startswith(f"push/joint: FBFM vs RTC: {points:+.1f} points; {only_f} episodes only FBFM solved, "
                              f"{only_r} only RTC; exact McNemar p = ")
    # the exact two-sided McNemar p of the discordant pairs, by the binomial tail
    k, n = min(only_f, only_r), only_f + only_r
    p = min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)
    assert f"p = {p:.3g} (40 paired episodes)" in said[0]


def test_methods_are_named_tuples():
    assert all(isinstance(m, M.Method) for m in M.METHODS.values())
    assert M.METHODS["bid"].bid and not M.METHODS["fbfm"].bid and M.METHODS["sync"].synchronous
    assert store.groups(("sync", "bid", "fbfm")) == [("sync", "fbfm"), ("bid",)]


def test_progress_says_what_compiles_then_counts_runs_with_rate_and_eta():
    out = io.StringIO()
    p = Progress(total=40, programs=2, stream=out)
    p.compiling("push/joint none,fbfm")
    p.finished("push/joint none,fbfm", 10, 2.0)
    p.compiling("push/joint bid")
    p.finished("push/joint bid", 30, 4.0)
    lines = out.getvalue().splitlines()
    assert lines[0] == "compiling push/joint none,fbfm, 1 of 2 programs"
    assert lines[1] == "push/joint none,fbfm: 10 of 40 episode runs (25%), 5.0 runs/s, ETA 6 s + compiles"
    assert lines[2] == "compiling push/joint bid, 2 of 2 programs"
    assert lines[3] == "push/joint bid: 40 of 40 episode runs (100%), 6.7 runs/s, ETA 0 s"
    silent = io.StringIO()
    Progress(1, 1, enabled=False, stream=silent).compiling("x")
    assert silent.getvalue() == ""


def test_atomic_write_replaces_whole_files_and_leaves_nothing_on_failure(tmp_path):
    path = tmp_path / "sub" / "f.json"
    fio.atomic_write_text(path, "first")
    assert path.read_text() == "first"

    def broken(f):
        f.write("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        fio.atomic_write(path, broken)
    assert path.read_text() == "first" and sorted(p.name for p in path.parent.iterdir()) == ["f.json"]
    fio.atomic_write_bytes(path, b"\x00\x01")
    assert path.read_bytes() == b"\x00\x01"


def test_io_is_a_leaf_module():
    # models, sim and apps can all use it: it imports the standard library only.
    text = pathlib.Path(fio.__file__).read_text()
    imports = [ln.split()[1] for ln in text.splitlines() if ln.startswith(("import ", "from "))]
    assert set(imports) <= {"__future__", "os", "pathlib", "tempfile", "collections.abc", "typing"}


def test_compilation_cache_folder():
    assert cli.cache_dir({"FBFM_JAX_CACHE": "off"}) is None
    assert cli.cache_dir({"FBFM_JAX_CACHE": "/x/y"}) == pathlib.Path("/x/y")
    assert cli.cache_dir({"XDG_CACHE_HOME": "/c"}) == pathlib.Path("/c/fbfm-jax/xla")
    assert cli.cache_dir({}) == pathlib.Path.home() / ".cache" / "fbfm-jax" / "xla"


def test_interruptible_returns_the_result_and_reraises_errors():
    from fbfm_jax.apps.interrupt import interruptible

    assert interruptible(lambda: 41 + 1, lambda: "unused") == 42
    with pytest.raises(ValueError, match="--kp"):
        interruptible(lambda: (_ for _ in ()).throw(ValueError("--kp: bad")), lambda: "unused")
