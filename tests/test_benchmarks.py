"""The benchmarks' own measuring helpers (closed-form cases; the timings themselves are never asserted)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.closed_loop import main as closed_loop_main
from benchmarks.common import program_bytes, saver, write


def test_program_bytes_counts_arguments_outputs_and_temporaries_once():
    x = jnp.zeros(1000, jnp.float32)
    # x + 1: a 4000-byte argument and a 4000-byte output, nothing else.
    assert program_bytes(jax.jit(lambda x: x + 1).lower(x).compile()) == 8000
    # Donated, the output reuses the argument's buffer: counted once.
    assert program_bytes(jax.jit(lambda x: x + 1, donate_argnums=0).lower(x).compile()) == 4000
    assert program_bytes(None) is None


def test_a_benchmark_stopped_early_keeps_the_rows_it_measured(tmp_path):
    """Rows are saved as they come, flagged partial until the benchmark's last write; the report says so."""
    from benchmarks.report import _prov

    path = tmp_path / "r.json"
    record = {"rows": [{"batch": 1}]}
    saver(path, "benchmarks.x")(record)  # a time limit would stop the benchmark here
    first = json.loads(path.read_text())
    assert first["partial"] is True and first["rows"] == [{"batch": 1}]
    assert first["provenance"]["command"].startswith("python -m benchmarks.x")
    from models.layers import attention_layout
    assert first["provenance"]["default_attention"] == attention_layout("auto")  # what `xla` traced here
    assert "partial: the run stopped at its time limit" in _prov(first)
    record["rows"].append({"batch": 64})
    write(path, record, "benchmarks.x")
    final = json.loads(path.read_text())
    assert "partial" not in final and final["rows"] == [{"batch": 1}, {"batch": 64}]
    assert "partial" not in _prov(final) and "partial" not in record


def test_rows_of_a_stopped_run_are_read_back_from_its_log(tmp_path):
    from benchmarks.report import _log_rows

    log = tmp_path / "log.txt"
    log.write_text("Failed to import warp: {x}\n{'batch': 1, 'us': 40.5}\n"
                   "guided {'wall_ms': 4.4, 'kinds': [{'k': 1}]}\n"
                   "wrote nothing\n{'batch': 64, 'us': \n")  # the last line cut off by the time limit
    assert _log_rows(log) == [("", {"batch": 1, "us": 40.5}), ("guided", {"wall_ms": 4.4, "kinds": [{"k": 1}]})]


def test_layouts_section_reads_each_layout_and_its_ratio(tmp_path):
    """Section 11 tabulates the chunk per attention layout and each scan's guided / unguided from the record."""
    from benchmarks.report import _layouts_section

    prov = {"device": "gpu:X", "jax": "0", "commit": "abc", "date": "d", "command": "c"}
    r = {"provenance": prov, "ms_per_chunk": {"sampler": 4.0, "sampler_world": 5.0, "sampler_heads": 3.0,
                                              "sampler_world_heads": 3.5, "sampler_pallas": 9.0,
                                              "sampler_world_pallas": 9.5},
         "variants_ms_per_chunk": {"4096": {"unguided": 50.0, "guided": 110.0, "unguided_heads": 40.0,
                                            "guided_heads": 100.0}},
         "variants_max_abs_change": {"4096": {"guided_heads": 2e-6}}}
    lines = _layouts_section(tmp_path, [r])
    assert "| tokens (default) | 4.00 | 5.00 |" in lines and "| heads | 3.00 | 3.50 |" in lines
    assert "| 4096 | tokens (default) | 50.00 | 110.00 | 2.20 |  |" in lines
    assert "| 4096 | heads | 40.00 | 100.00 | 2.50 | 2.0e-06 |" in lines
    assert not any("pallas" in line for line in lines)  # the fused blocks are section 10's
    assert _layouts_section(tmp_path, [{"ms_per_chunk": {"sampler_world_pallas": 1.0}}]) == []
    counts = {"guided_heads": {"fusions": 112, "dots": 40, "custom_calls": 0, "transposes": 24,
                               "custom_call_targets": {"__cublas$lt$matmul": 29}}}
    (tmp_path / "hlo_counts_b4096.json").write_text(
        json.dumps({"provenance": prov, "batch": 4096, "device": "X", "programs": counts}))
    assert "| guided_heads | 112 | 40 | 24 | 29 |" in _layouts_section(tmp_path, [])
    # since the per-backend default, a record names the plain scan's layout; `_tokens` is the old program
    new = {**r, "provenance": {**prov, "default_attention": "heads"},
           "variants_ms_per_chunk": {"4096": {"unguided": 40.0, "guided": 100.0, "unguided_tokens": 50.0,
                                              "guided_tokens": 110.0}}, "variants_max_abs_change": {}}
    lines = _layouts_section(tmp_path / "none", [new])
    assert "| heads (default) | 4.00 | 5.00 |" in lines
    assert "| 4096 | heads (default) | 40.00 | 100.00 | 2.50 |  |" in lines
    assert "| 4096 | tokens | 50.00 | 110.00 | 2.20 |  |" in lines
    assert any("attention heads by default" in line for line in lines)


def test_kernel_classes_split_the_guided_excess_over_twice_unguided():
    """Each kind's share times the kernel time, per evaluation, grouped by class; the classes sum to the total."""
    from benchmarks.report import _excess_table, kernel_classes

    u = {"kernel_ms": 40.0, "busy_ms": 41.0, "kinds": [{"kind": "gemm_fusion_dot", "share": 0.5},
                                                        {"kind": "input_transpose_fusion", "share": 0.25},
                                                        {"kind": "loop_add_fusion", "share": 0.25}]}
    g = {"kernel_ms": 100.0, "busy_ms": 101.0, "kinds": [{"kind": "gemm_fusion_dot", "share": 0.3},
                                                          {"kind": "cublas-lt-matmul", "share": 0.1},
                                                          {"kind": "custom-call", "share": 0.1},
                                                          {"kind": "wrapped_transpose", "share": 0.2},
                                                          {"kind": "loop_multiply_fusion", "share": 0.3}]}
    cu, cg = kernel_classes(u, 10), kernel_classes(g, 10)
    assert cu == {"matmuls": 2.0, "custom calls": 0.0, "transposes": 1.0, "element-wise and reductions": 1.0,
                  "kinds past the top list": 0.0}
    assert cg["matmuls"] == pytest.approx(4.0) and cg["custom calls"] == pytest.approx(1.0)
    assert cg["transposes"] == pytest.approx(2.0) and cg["element-wise and reductions"] == pytest.approx(3.0)
    assert sum(cg.values()) == pytest.approx(10.0)
    # A record without kernel_ms falls back to busy time; a top list short of 100% leaves the rest over.
    assert kernel_classes({"busy_ms": 20.0, "kinds": [{"kind": "custom-call", "share": 0.75}]}, 2) == {
        "matmuls": 0.0, "custom calls": 7.5, "transposes": 0.0, "element-wise and reductions": 0.0,
        "kinds past the top list": 2.5}
    lines = _excess_table({"evaluations": 10, "programs": {"unguided": u, "guided": g}})
    assert "| matmuls | 2.000 | 4.000 | 2.00 | +0.000 |" in lines
    assert "| custom calls | 0.000 | 1.000 | | +1.000 |" in lines
    assert "| element-wise and reductions | 1.000 | 3.000 | 3.00 | +1.000 |" in lines
    assert "| all | 4.000 | 10.000 | 2.50 | +2.000 |" in lines


def test_hlo_counts_count_each_instruction_kind():
    from benchmarks.hlo_counts import counts, custom_call_targets

    x = jnp.ones((4, 3))
    hlo = jax.jit(lambda x: (x @ x.T).T + 1).lower(x).as_text(dialect="hlo")
    # Unoptimised: one dot, the two transposes as written, no fusion yet.
    assert counts(hlo) == {"fusions": 0, "dots": 1, "custom_calls": 0, "transposes": 2}
    assert counts("%t = f32[2,3]{1,0} transpose(%p), dimensions={1,0}\n"
                  "%f = f32[2]{0} fusion(%t), kind=kLoop\n") == {"fusions": 1, "dots": 0, "custom_calls": 0,
                                                                 "transposes": 1}
    gemm = '%g = (f32[8,8]{1,0}, s8[0]{0}) custom-call(%a, %b), custom_call_target="__cublas$lt$matmul", x=1\n'
    hlo = gemm * 2 + '%c = f32[8]{0} custom-call(%a), custom_call_target="__triton", y=2\n'
    assert custom_call_targets(hlo) == {"__cublas$lt$matmul": 2, "__triton": 1}
    assert custom_call_targets("%t = f32[2,3]{1,0} transpose(%p), dimensions={1,0}\n") == {}


def test_closed_loop_rejects_unknown_sections(capsys):
    with pytest.raises(SystemExit):
        closed_loop_main(["--sections", "throughput,latency"])
    err = capsys.readouterr().err
    assert "--sections" in err and "latency" in err and "paper_sized" in err


def _synthetic_gpu_trace():
    """Two runs of one program on a GPU: kernels on two streams, one copy, module spans; host and op rows beside."""
    meta = [("process_name", 1, None, "/device:GPU:0"), ("process_name", 2, None, "/host:CPU"),
            ("thread_name", 1, 10, "Stream #1(Compute)"), ("thread_name", 1, 13, "Stream #2(Compute)"),
            ("thread_name", 1, 11, "XLA Modules"), ("thread_name", 1, 12, "XLA Ops"), ("thread_name", 2, 20, "python")]
    events = [{"ph": "M", "name": n, "pid": pid, **({} if tid is None else {"tid": tid}), "args": {"name": v}}
              for n, pid, tid, v in meta]

    def x(pid, tid, ts, dur, name, op=None):
        return {"ph": "X", "pid": pid, "tid": tid, "ts": ts, "dur": dur, "name": name,
                **({"args": {"hlo_op": op}} if op else {})}
    events += [
        # run 1: two kernels, a predicate copy, a module span of 25 us
        x(1, 10, 0.0, 10.0, "gemm_a", "dot.1"), x(1, 10, 12.0, 8.0, "loop_fusion", "fusion.2"),
        x(1, 10, 20.0, 2.0, "MemcpyDtoH"), x(1, 11, 0.0, 25.0, "jit_guided"),
        # run 2: the same two ops overlapping on two streams, a module span of 20 us
        x(1, 10, 100.0, 10.0, "gemm_a", "dot.1"), x(1, 13, 105.0, 10.0, "loop_fusion", "fusion.2"),
        x(1, 11, 100.0, 20.0, "jit_guided"),
        # rows that must not count: the per-op summary and the host
        x(1, 12, 0.0, 25.0, "dot.1"), x(2, 20, 0.0, 500.0, "PjitFunction(guided)"),
    ]
    return {"traceEvents": events}


def test_kernel_profile_counts_device_kernels_once_and_measures_gaps():
    from benchmarks.kernel_profile import device_events, summarise

    streams, modules = device_events(_synthetic_gpu_trace())
    assert len(streams) == 5 and len(modules) == 2
    s = summarise(streams, modules, runs=2)
    assert s["device_trace"] and s["kernels"] == 2.0 and s["memcpy"] == 0.5
    # busy: run 1 covers 10 + 8 + 2 us; run 2's overlapping kernels cover 100..115 = 15 us once.
    assert s["busy_ms"] == pytest.approx((20.0 + 15.0) / 2 / 1e3)
    assert s["span_ms"] == pytest.approx(22.5e-3) and s["span_kind"] == "module"
    assert s["gap_ms"] == pytest.approx(22.5e-3 - 17.5e-3)
    assert s["median_kernel_us"] == 10.0
    top = {t["op"]: t for t in s["top"]}
    assert top["dot.1"]["per_run"] == 1.0 and top["dot.1"]["mean_us"] == 10.0
    assert top["fusion.2"]["mean_us"] == 9.0
    assert sum(t["share"] for t in s["top"]) == pytest.approx(1.0)
    # Kinds group ops by name without XLA's numeric suffix: dot.1 and dot.7 are one kind.
    ev = [{"ts": float(i), "dur": d, "name": "k", "args": {"hlo_op": op}}
          for i, (op, d) in enumerate([("dot.1", 3.0), ("dot.7", 5.0), ("fusion_2", 2.0)])]
    kinds = {k["kind"]: k for k in summarise(ev, [], runs=1)["kinds"]}
    assert set(kinds) == {"dot", "fusion"} and kinds["dot"]["per_run"] == 2.0
    assert kinds["dot"]["share"] == pytest.approx(0.8) and kinds["fusion"]["share"] == pytest.approx(0.2)
    # Without module rows the span is the whole stretch over the runs: an upper bound.
    s2 = summarise(streams, [], runs=2)
    assert s2["span_kind"] == "upper_bound" and s2["span_ms"] == pytest.approx(115.0 / 2 / 1e3)
    # A trace with no device streams (the CPU) says so; a run count below 1 is refused by name.
    assert summarise([], [], runs=2) == {"device_trace": False}
    with pytest.raises(ValueError, match="runs must be >= 1"):
        summarise(streams, modules, runs=0)


def test_push_sequence_ending_stats_closed_form():
    from benchmarks.diagnose_push_sequence import ending_stats

    # Goal A at (0.3, 0), goal B at the origin: the A->B line is the x axis, "along" points from B towards A.
    cond = np.array([[0.3, 0.0, 0.0, 0.0], [0.3, 0.0, 0.0, 0.0]])
    final = np.zeros((2, 9))
    final[0, 2:4] = [0.03, 0.12]  # puck 3 cm short of B along the line, 12 cm across it, at rest
    final[0, 0:2] = [0.03, 0.235]  # pusher 0.115 m from the puck
    final[1, 2:4] = [-0.05, -0.04]  # puck past B (negative along), 4 cm across, still moving
    final[1, 0:2] = [-0.05, 0.06]
    final[1, 6:8] = [0.02, 0.0]
    s = ending_stats(final, cond)
    assert s["failed_fraction_puck_at_rest"] == 0.5
    assert s["failed_median_pusher_to_puck_m"] == pytest.approx((0.115 + 0.10) / 2)
    assert s["failed_median_offset_across_ab_m"] == pytest.approx((0.12 + 0.04) / 2)
    assert s["failed_median_offset_along_ab_m"] == pytest.approx((0.03 - 0.05) / 2)
    assert s["failed_median_puck_to_b_m"] == pytest.approx((np.hypot(0.03, 0.12) + np.hypot(0.05, 0.04)) / 2)
    assert all(v is None for v in ending_stats(np.zeros((0, 9)), np.zeros((0, 4))).values())


def test_program_outputs_compare_flags_every_kind_of_difference(tmp_path, capsys):
    from benchmarks.program_outputs import differing, main

    a = {"x": np.array([1.0, np.nan]), "n": np.arange(3), "only_a": np.zeros(1)}
    assert differing(a, dict(a)) == []
    b = {"x": np.array([1.0, np.nan]), "n": np.arange(3)}
    assert differing(a, b) == ["only_a"]  # a missing array; NaN equals NaN
    assert differing(b, {**b, "x": np.array([np.nextafter(1.0, 2.0), np.nan])}) == ["x"]  # one ulp
    assert differing(b, {**b, "n": np.arange(3, dtype=np.int16)}) == ["n"]  # same values, other dtype
    assert differing(b, {**b, "n": np.arange(3)[None]}) == ["n"]  # same values, other shape
    np.savez(tmp_path / "a.npz", **b)
    np.savez(tmp_path / "b.npz", **{**b, "x": np.array([2.0, np.nan])})
    assert main(["--compare", str(tmp_path / "a.npz"), str(tmp_path / "a.npz")]) == 0
    assert main(["--compare", str(tmp_path / "a.npz"), str(tmp_path / "b.npz")]) == 1
    assert "2 arrays; 1 differ\n  x" in capsys.readouterr().out


def test_delay_curve_groups_rows_by_cell_and_method_sorted_by_delay():
    """benchmarks.delay_curve: one point per record's delay, sync (no delay of its own) left out, points sorted
    by delay, two records at the same delay refused, and so are records at different temperatures (a record
    before the flag counts as temperature 1) or clocks."""
    from benchmarks import delay_curve

    def record(delay, success):
        row = {"task": "push", "arch": "joint", "episodes": 10, "ci_low": 0.0, "ci_high": 1.0}
        return {"config": {"delay": delay}, "rows": [dict(row, method="rtc", success=success),
                                                     dict(row, method="sync", success=1.0)]}

    data = delay_curve.curves([record(8, 0.3), record(2, 0.9), record(4, 0.6)])
    assert list(data) == ["push/joint"] and list(data["push/joint"]) == ["rtc"]
    assert [(p["delay"], p["success"]) for p in data["push/joint"]["rtc"]] == [(2, 0.9), (4, 0.6), (8, 0.3)]
    with pytest.raises(ValueError, match="two records give push/joint/rtc at delay 4"):
        delay_curve.curves([record(4, 0.6), record(4, 0.5)])
    cold = record(2, 0.9)
    cold["config"]["temperature"] = 0.0
    with pytest.raises(ValueError, match=r"the records differ in temperature \(0.0, 1.0\)"):
        delay_curve.curves([record(8, 0.3), cold])
    warm = record(2, 0.9)
    warm["config"]["temperature"] = 1.0
    assert delay_curve.shared_settings([record(8, 0.3), warm])["temperature"] == 1.0
    state = record(2, 0.9)
    state["config"]["clock_stages"] = "state"  # the state clock is another program: not one curve with lockstep's
    with pytest.raises(ValueError, match=r"the records differ in clock_stages \(both, state\)"):
        delay_curve.curves([record(8, 0.3), state])


def test_clip_bound_is_the_largest_normalised_token_norm_rounded_up():
    """benchmarks.clip_bound: token norms are taken per state slot and per action in model units (the normaliser
    maps each coordinate's [lo, hi] to [-1, 1]), and the bound is the largest of them rounded up to a tenth."""
    import numpy as np

    from benchmarks import clip_bound
    from models.normalize import Normalizer

    norm = Normalizer(np.zeros(2), np.full(2, 2.0), np.zeros(1), np.ones(1), np.zeros(0), np.ones(0))
    z = [np.array([[[2.0, 2.0], [1.0, 1.0]]])]  # model units (1, 1) and (0, 0): norms sqrt 2 and 0
    a = [np.array([[[1.0], [0.0]]]), np.array([[0.5]])]  # model units 1, -1 and 0
    norms = clip_bound.token_norms(z, a, norm)
    np.testing.assert_allclose(np.sort(norms["state"]), [0.0, np.sqrt(2.0)], rtol=1e-6)
    np.testing.assert_allclose(np.sort(norms["action"]), [0.0, 1.0, 1.0], rtol=1e-6)
    assert clip_bound.bound(norms) == 1.5  # sqrt 2 = 1.414... rounded up to a tenth


def _fake_sweep(campaign, name, config, successes):
    """A sweep record and store as `fbfm sweep` writes them: rows per value, v_<label>.npz per point."""
    import json

    import numpy as np

    (campaign / name).mkdir(parents=True)
    rows = []
    for label, s in successes.items():
        s = np.asarray(s, bool)
        np.savez(campaign / name / f"v_{label}.npz", success=s)
        rows.append({"label": label, "value": float(label), "success": float(s.mean()), "p95_action_norm": 1.0,
                     "clipped_fraction": 0.0})
    (campaign / f"{name}.json").write_text(json.dumps({"config": config, "rows": rows, "order": list(successes)}))


def test_steps_study_picks_the_smallest_K_that_qualifies_in_every_default_sweep(tmp_path):
    """benchmarks.sweep_study: K qualifies when at most 1 point below K = 10 and, if below, not significantly;
    the chosen K qualifies in every Euler sweep, and a reuse sweep does not vote."""
    import numpy as np

    from benchmarks import sweep_study

    n = 200
    ref = np.r_[np.ones(100), np.zeros(100)]
    worse = ref.copy()
    worse[:40] = 0  # 40 episodes lost, none gained: 20 points below, p ~ 1e-12
    slightly = ref.copy()
    slightly[:1] = 0  # half a point below: within 1 point
    base = {"task": "push", "arch": "joint", "solver": "euler", "native_every": 1, "episodes": n}
    _fake_sweep(tmp_path, "steps_rtc_euler", base | {"method": "rtc"}, {"2": worse, "4": slightly, "10": ref})
    _fake_sweep(tmp_path, "steps_fbfm_euler", base | {"method": "fbfm"}, {"2": ref, "4": ref, "10": ref})
    _fake_sweep(tmp_path, "steps_fbfm_reuse2", base | {"method": "fbfm", "native_every": 2},
                {"2": ref, "4": worse, "10": ref})
    study = sweep_study.steps_study(tmp_path)
    assert study["sweeps"]["steps_rtc_euler"]["smallest_qualifying_K"] == 4
    assert study["sweeps"]["steps_fbfm_euler"]["smallest_qualifying_K"] == 2
    assert study["default_solver_sweeps"] == 2 and study["chosen_K"] == 4
    assert sweep_study.qualifies(ref, worse)[0] is False and sweep_study.qualifies(ref, slightly)[0] is True
    # Either condition alone fails: 1 point below but significant (40 of 4000 lost, none gained), and 2 points
    # below but not significant (4 of 200 lost, 0 gained: p = 0.125).
    big = np.r_[np.ones(2000), np.zeros(2000)]
    sig = big.copy()
    sig[:40] = 0
    assert sweep_study.qualifies(big, sig) == (False, pytest.approx(2 * 0.5**40))
    two = ref.copy()
    two[:4] = 0
    ok, p = sweep_study.qualifies(ref, two)
    assert ok is False and p == pytest.approx(0.125)


def test_safeguard_study_counts_collapses_against_the_smallest_gain(tmp_path):
    """A gain collapses when its success is more than 3 points below the smallest gain's; the best guarded gain
    is paired with the best unguarded one on the same episodes."""
    import numpy as np

    from benchmarks import sweep_study

    ones, half = np.ones(100), np.r_[np.ones(50), np.zeros(50)]
    drop = np.r_[np.ones(96), np.zeros(4)]  # 4 points below the smallest gain's 100%
    base = {"task": "push", "arch": "joint", "episodes": 100}
    _fake_sweep(tmp_path, "kp_none_push_joint", base | {"safeguard": "none"},
                {"0.1": ones, "10": drop, "100": half})
    guarded_best = np.r_[np.zeros(3), np.ones(97)]  # 97%: loses the first 3 episodes, at kp 10
    _fake_sweep(tmp_path, "kp_trust_region_push_joint", base | {"safeguard": "trust_region", "rho": 1.0},
                {"0.1": np.r_[np.ones(96), np.zeros(4)], "10": guarded_best, "100": guarded_best})
    cells = sweep_study.safeguard_study(tmp_path)["cells"]["push/joint"]
    assert cells["none"]["collapses"] == [10.0, 100.0] and cells["trust_region"]["collapses"] == []
    # Ties between kp 10 and 100 go to the gain nearest 1; the unguarded best (kp 0.1, all solved) pairs with it.
    assert cells["trust_region"]["best_kp"] == 10.0
    vs = cells["trust_region"]["best_vs_unguarded_best"]
    assert (vs["only_guarded"], vs["only_unguarded"]) == (0, 3) and vs["gap"] == pytest.approx(-0.03)
    assert "best_vs_unguarded_best" not in cells["none"]


def test_safeguard_study_pairs_baselines_by_checkpoint_and_names_other_models_cells(tmp_path):
    """A sweep on another checkpoint directory is its own cell; its RTC baseline is the eval store made with the
    same checkpoint (by digest), never the store of another model of the same task and architecture."""
    import json

    import numpy as np

    from benchmarks import sweep_study

    camp, base = tmp_path / "gains", tmp_path / "evals"
    camp.mkdir()
    cfg = {"task": "push", "arch": "joint", "episodes": 4, "safeguard": "none", "seed": 0, "disturb": "default",
           "delay": 8, "execution": 0, "checkpoints": "elsewhere/ck"}
    _fake_sweep(camp, "kp_none_push_joint_other", cfg, {"1": np.ones(4)})
    (camp / "kp_none_push_joint_other" / "config.json").write_text(json.dumps({"checkpoints": {"push_joint": "B"}}))
    for name, digest, solved in (("shipped", "A", [0, 0, 0, 0]), ("other", "B", [1, 0, 0, 0])):
        (base / name).mkdir(parents=True)
        (base / name / "config.json").write_text(json.dumps(
            {"tasks": ["push"], "archs": ["joint"], "methods": ["rtc"], "seed": 0, "disturb": "default", "delay": 8,
             "execution": 0, "episodes": 4, "checkpoints": {"push_joint": digest}}))
        np.savez(base / name / "push_joint_rtc_000000.npz", **{"rtc/success": np.asarray(solved, bool)})
    cells = sweep_study.safeguard_study(camp, [base])["cells"]
    assert list(cells) == ["push/joint (elsewhere/ck)"]
    vs = cells["push/joint (elsewhere/ck)"]["none"]["best_vs_rtc"]
    assert vs["baseline"] == pytest.approx(0.25) and (vs["only_best"], vs["only_baseline"]) == (3, 0)


def test_splice_summary_gap_is_the_mean_paired_difference_and_its_interval(tmp_path):
    """benchmarks.splice_summary: the gap and its half-width from the discordant counts equal the mean and
    1.96 standard errors of the per-episode differences; the plain arm of p and L is p0 and L0 (fraction 0)."""
    from benchmarks.splice_summary import paired_gap, summarise

    rng = np.random.default_rng(0)
    a, b = rng.random(1000) < 0.3, rng.random(1000) < 0.35
    d = b.astype(float) - a.astype(float)
    gap, half = paired_gap(int(np.sum(b & ~a)), int(np.sum(a & ~b)), d.size)
    np.testing.assert_allclose(gap, d.mean(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(half, 1.96 * d.std() / np.sqrt(d.size), rtol=1e-12)
    row = {"episodes": 10, "vs_rtc_wins": 3, "vs_rtc_losses": 1, "vs_rtc_p": 0.6, "clipped_fraction": 0.0}
    methods = [dict(row, method=m, success=s) for m, s in
               (("sync", 0.9), ("rtc", 0.2), ("fbfm", 0.4), ("fbfm_own_context", 0.4))]
    for tag in ("p0", "p_f50"):
        (tmp_path / f"{tag}.json").write_text(json.dumps({"rows": methods}))
    table = summarise(tmp_path)
    assert [(r["run"], r["splice_fraction"]) for r in table] == [("p0", 0.0), ("p_f50", 0.5)]
    assert table[0]["fbfm_minus_rtc"] == pytest.approx(0.2)


def test_revealed_summary_reads_each_arms_gap_and_its_coupling_ratios(tmp_path):
    """benchmarks.revealed_summary: an arm without its evaluation record is left out; the gap is the paired one
    (wins - losses) / n; the state-clock evaluation and both coupling screens are read where present, the exact
    context's ratio is its oracle distance over RTC's."""
    from benchmarks.revealed_summary import summarise

    row = {"arch": "stagewise", "episodes": 10, "vs_rtc_wins": 3, "vs_rtc_losses": 1, "vs_rtc_p": 0.6,
           "clipped_fraction": 0.01,
           "vs_none_wins": 4, "vs_none_losses": 0, "vs_none_p": 0.1}
    methods = [dict(row, method=m, success=s) for m, s in
               (("sync", 0.9), ("none", 0.2), ("rtc", 0.2), ("fbfm", 0.4), ("fbfm_own_context", 0.3))]
    (tmp_path / "a.json").write_text(json.dumps({"rows": methods}))
    state = [dict(m, vs_rtc_wins=1, vs_rtc_losses=2) for m in methods]
    (tmp_path / "a_state_clock.json").write_text(json.dumps({"rows": state}))
    cell = {"fbfm_over_rtc": 0.8, "fbfm_instant_over_rtc": 0.5, "fbfm_out_of_range_fraction": 0.0,
            "oracle_distance": {"none": 0.5, "rtc": 0.5, "fbfm": 0.4}, "oracle_distance_exact_context": 0.1}
    (tmp_path / "push_stagewise_rv_a_kicked.json").write_text(json.dumps({"cells": [cell]}))
    arms = {"a": ("push", "arm", str(tmp_path), "rv_a"), "missing": ("push", "arm", str(tmp_path), "rv_m")}
    (entry,) = summarise(arms, tmp_path)
    assert entry["run"] == "a" and entry["fbfm_minus_rtc"] == pytest.approx(0.2)
    assert entry["fbfm_minus_none"] == pytest.approx(0.4) and entry["fbfm_vs_none_p"] == 0.1
    assert entry["state_clock_fbfm_minus_rtc"] == pytest.approx(-0.1)
    assert entry["lockstep_fbfm_over_rtc"] == 0.8 and entry["lockstep_exact_context_over_rtc"] == pytest.approx(0.2)
    assert "state_clock_fbfm_over_rtc" not in entry and "t0_fbfm_minus_rtc" not in entry
    # a control evaluated without fbfm_own_context, with a temperature-0 record beside it
    (tmp_path / "c.json").write_text(json.dumps({"rows": methods[:4]}))
    cold = [dict(m, vs_rtc_wins=0, vs_rtc_losses=5, success=0.5) for m in methods[:4]]
    (tmp_path / "c_t0.json").write_text(json.dumps({"rows": cold}))
    (control,) = summarise({"c": ("push", "control", str(tmp_path), "rv_c")}, tmp_path)
    assert not any(k.startswith("fbfm_own_context_") for k in control)
    assert control["t0_fbfm_minus_rtc"] == pytest.approx(-0.5) and control["t0_sync_success"] == 0.5
    # a joint arm: its screen has no exact-context ceiling (the joint flow has no context to set right)
    (tmp_path / "j.json").write_text(json.dumps({"rows": [dict(m, arch="joint") for m in methods[:4]]}))
    joint_cell = {k: v for k, v in cell.items() if k != "oracle_distance_exact_context"}
    (tmp_path / "push_joint_rv_j_kicked.json").write_text(json.dumps({"cells": [joint_cell]}))
    (joint,) = summarise({"j": ("push", "joint arm", str(tmp_path), "rv_j")}, tmp_path)
    assert joint["arch"] == "joint" and joint["lockstep_fbfm_over_rtc"] == 0.8
    assert "lockstep_exact_context_over_rtc" not in joint


def test_outcome_split_bins_paired_outcomes_by_the_episodes_kick_step(tmp_path):
    """benchmarks.outcome_split: chunks are read in episode order across method groups; episodes without a kick
    come first, each bin [lo, lo + w) holds exactly its kick steps, empty bins are left out; the kick steps are
    the ones the evaluation's resets draw (none with disturbances off, all inside the task's window); the per-slot
    state errors average each group's episodes, slot by slot."""
    from benchmarks.outcome_split import kick_steps, outcomes, slot_errors, split
    from fbfm_jax.apps import store as S
    from sim import registry

    methods = ("rtc", "fbfm", "bid")  # bid is a group of its own
    rng = np.random.default_rng(0)
    full = {m: {"success": rng.random(6) < 0.5, "clipped_fraction": rng.random(6).astype(np.float32),
                "max_action_norm": rng.random(6).astype(np.float32),
                "state_error_slots": rng.random((6, 3)).astype(np.float32)} for m in methods}
    for group in S.groups(methods):
        for start, size in S.chunks(6, 4):
            np.savez(S.chunk_path(tmp_path, "push", "joint", group, start),
                     **{f"{m}/{f}": v[start:start + size] for m in group for f, v in full[m].items()})
    read = outcomes(tmp_path, "push", "joint", methods, 6, 4)
    for m in methods:
        for f in full[m]:
            np.testing.assert_array_equal(read[m][f], full[m][f])
    kick = np.array([-1, 3, 4, 9, -1, 14])
    rows = split(kick, read, 5)
    assert [(r["kick"], r["episodes"]) for r in rows] == [("no kick", 2), ("0-4", 2), ("5-9", 1), ("10-14", 1)]
    assert rows[1]["fbfm"]["success"] == pytest.approx(full["fbfm"]["success"][[1, 2]].mean())
    assert rows[0]["rtc"]["max_action_norm"] == pytest.approx(full["rtc"]["max_action_norm"][[0, 4]].max())
    with pytest.raises(ValueError, match="--bin"):
        split(kick, read, 0)
    slots = slot_errors(kick, read)
    assert list(slots) == ["no kick", "kicked"]
    np.testing.assert_allclose(slots["no kick"]["rtc"], full["rtc"]["state_error_slots"][[0, 4]].mean(0), rtol=1e-6)
    np.testing.assert_allclose(slots["kicked"]["bid"], full["bid"]["state_error_slots"][[1, 2, 3, 5]].mean(0),
                               rtol=1e-6)
    assert list(slot_errors(np.full(6, -1), read)) == ["no kick"]

    lo, hi = registry.default_config("ball_stop").disturb_window
    steps = kick_steps("ball_stop", 0, 64, "default")
    assert ((steps == -1) | ((steps >= lo) & (steps < hi))).all() and 0 < (steps >= 0).sum() < 64
    assert (kick_steps("ball_stop", 0, 64, "off") == -1).all()
