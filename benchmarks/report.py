"""Writes the generated documentation from the JSON records: docs/*.md and the README's headline table.

    python -m benchmarks.report            # write docs/findings.md, performance.md, training.md,
                                           # results_index.md, docs/batch_scaling.png, README headline
    python -m benchmarks.report --check    # exit 1 when a generated file differs from what this writes

Every number in the pages comes from the records under results/ and from
checkpoints/manifest.json; each table names the device, commit, date, JAX
version and command that produced its record. The pages are pure functions of
the records (no JAX), so the check is fast and exact; the plot is written but
not checked (its bytes depend on the matplotlib version).
"""

from __future__ import annotations

import argparse
import ast
import json
import pathlib
import sys

from benchmarks import report_docs

ROOT = pathlib.Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
DOCS = ROOT / "docs"


def _load(path: pathlib.Path) -> dict | None:
    """A record, with the repository path it was read from (`_file`) for its link."""
    return dict(json.loads(path.read_text()), _file=_repo_path(path)) if path.is_file() else None


def _prov(r: dict) -> str:
    p = r["provenance"]
    stopped = (" (partial: the run stopped at its time limit; these are the rows it measured)"
               if r.get("partial") else "")
    # `--kernels xla` (and a plain scan) traces attention heads-first on a GPU since commit 788fbf6: say which
    layout = f", attention {p['default_attention']} by default" if p.get("default_attention") else ""
    record = f"; record [{r['_file'].rsplit('/', 1)[-1]}](../{r['_file']})" if "_file" in r else ""
    return (f"{p['device']}, JAX {p['jax']}, commit {p['commit']}{layout}, {p['date']}; command: "
            f"`{p['command']}`{stopped}{record}")


def overhead_table(g: dict) -> list[str]:
    lines = ["| model | batch | unguided ms / eval | FBFM-guided ms / eval | guided / unguided |",
             "|---|---|---|---|---|"]
    for r in g["overhead"]:
        lines.append(f"| {r['arch']} | {r['batch']} | {r['unguided_ms_per_eval']:.3f} | "
                     f"{r['guided_ms_per_eval']:.3f} | "
                     f"{r['ratio']:.2f} |")
    return lines


def _mem(n) -> str:
    if not n:
        return ""
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.0f} MiB"


def _compile_rows(rec: dict) -> list[str]:
    """Section 5 rows of one closed-loop record (its throughput and paper-sized programs)."""
    dev = rec["provenance"]["device"]
    rows = [f"| {dev} | push, joint, {r['episodes']} episodes | {r['compile_s']:.1f} | | "
            f"{_mem(r.get('program_bytes'))} |" for r in rec.get("throughput", [])]
    ps = rec.get("paper_sized")
    if ps:
        rows.append(f"| {dev} | push_sequence ({ps['steps']} steps), joint, 3 x {ps['episodes_per_method']} episodes | "
                    f"{ps['compile_s']:.1f} | {_mem(ps.get('peak_memory_bytes'))} | {_mem(ps.get('program_bytes'))} |")
    return rows


def plot_scaling(g: dict, c: dict | None, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2 if c else 1, figsize=(9 if c else 5, 3.4), squeeze=False)
    ax = axes[0][0]
    for arch in ("joint", "stagewise"):
        rows = [r for r in g["overhead"] if r["arch"] == arch]
        ax.plot([r["batch"] for r in rows], [r["ratio"] for r in rows], marker="o", label=arch)
    ax.axhline(2.0, color="grey", ls="--", lw=0.8, label="floor ~2 (forward + input VJP)")
    ax.set_xscale("log")
    ax.set_xlabel("batch")
    ax.set_ylabel("guided / unguided time per evaluation")
    ax.legend(fontsize=8)
    if c:
        ax = axes[0][1]
        rows = c["throughput"]
        ax.plot([r["episodes"] for r in rows], [r["env_steps_per_s"] for r in rows], marker="o")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("episodes per batch")
        ax.set_ylabel("environment steps / s (model + FBFM + MJX)")
    fig.suptitle(g["provenance"]["device"], fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _dispatch_note(profile: dict, breakdowns: list) -> list[str]:
    """Reads a profile's measured times against the in-scan cost of an evaluation on the same device.

    The profile times single calls of AOT-compiled programs; where one call at
    batch 1 costs several in-scan evaluations, every time in the table carries
    that dispatch, so only its columns compare with each other.
    """
    dev = profile["provenance"]["device"]
    same = [b for b in breakdowns if b["provenance"]["device"] == dev and not b.get("xla_flags")]
    joint1 = [r for r in profile["profile"] if r["arch"] == "joint" and r["batch"] == 1]
    if not same or not joint1:
        return []
    in_scan = same[0]["ms_per_chunk"]["unguided"] / same[0]["evaluations"]
    call = joint1[0]["unguided_ms"]
    if call < 4 * in_scan:  # dispatch is a minor part of a call
        return []
    big = max(r["batch"] for r in profile["profile"])
    at_big = ", ".join(f"{r['arch']} {r['guided_ms']:.2f} ms plain, "
                       f"{r['remat_dots_time_ratio'] * r['unguided_ms']:.2f} ms remat"
                       for r in profile["profile"] if r["batch"] == big)
    return [f"On {dev} one unguided call at batch 1 takes {call:.2f} ms, an evaluation inside a scan "
            f"{in_scan:.2f} ms (section 8): each single-call time here carries milliseconds of dispatch, so its "
            f"ratios understate the field's (section 1 has those), but the guided and remat times compare "
            f"with each other (batch {big}: {at_big}).", ""]


# What each kind of kernel computes, for splitting a profile's time (benchmarks.kernel_profile's `kinds`: op
# names without XLA's numeric suffix). `custom-call` stays apart: the profile does not say what it runs.
_KERNEL_CLASSES = ("matmuls", "custom calls", "transposes", "element-wise and reductions", "kinds past the top list")


def kernel_classes(q: dict, evaluations: int) -> dict[str, float]:
    """ms per evaluation of one profiled program in each of _KERNEL_CLASSES.

    Each kind's share of the kernel time times that time (`kernel_ms`; records made before it was kept
    give their busy time, which also counts the copies); the kinds beyond the record's top list make
    the last class, so the classes sum to the total.
    """
    total = q.get("kernel_ms", q["busy_ms"]) / evaluations
    out = dict.fromkeys(_KERNEL_CLASSES, 0.0)
    for k in q["kinds"]:
        kind = k["kind"]
        cls = ("matmuls" if kind == "gemm_fusion_dot" or kind.startswith("cublas")
               else "custom calls" if kind == "custom-call"
               else "transposes" if "transpose" in kind else "element-wise and reductions")
        out[cls] += k["share"] * total
    out["kinds past the top list"] = total - sum(out.values())
    return out


def _excess_table(r: dict) -> list[str]:
    """Where a large-batch profile's guided program spends more than twice its unguided one, per class."""
    progs, n = r["programs"], r["evaluations"]
    out = []
    for g in (p for p in progs if p.startswith("guided")):
        u = "unguided" + g[len("guided"):]
        if not (progs.get(u, {}).get("kinds") and progs[g].get("kinds")):
            continue
        cu, cg = kernel_classes(progs[u], n), kernel_classes(progs[g], n)
        basis = ("kernel time" if "kernel_ms" in progs[g] else
                 "busy time (kernels and copies; this record predates `kernel_ms`)")
        out += [f"`{g}` against `{u}`: {basis} per evaluation, split by class with the kinds' shares (guided "
                "minus twice unguided is what keeps the ratio above 2):", "",
                "| class | unguided ms | guided ms | guided / unguided | guided - 2 x unguided ms |",
                "|---|---|---|---|---|"]
        rows = [(c, cu[c], cg[c]) for c in _KERNEL_CLASSES] + [("all", sum(cu.values()), sum(cg.values()))]
        out += [f"| {c} | {a:.3f} | {b:.3f} |{f' {b / a:.2f} ' if a > 0 else ' '}| {b - 2 * a:+.3f} |"
                for c, a, b in rows] + [""]
    return out


def _block_table(rows: list[dict]) -> list[str]:
    """The table of benchmarks.fused_blocks' rows: one line per (batch, implementation), unguided and guided."""
    cells = {}
    out = ["| batch | implementation | unguided us | guided us | guided: largest change vs XLA |",
           "|---|---|---|---|---|"]
    for row in rows:
        cells.setdefault((row["batch"], row["impl"]), {})[row["program"]] = row

    def us(c, program):  # a stopped run may lack the guided program of its last cell
        return f"{c[program]['us_per_block']:.1f}" if program in c else "(not reached)"

    for (batch, impl), c in cells.items():
        change = c.get("guided", {}).get("max_abs_change")
        out += [f"| {batch} | {impl} | {us(c, 'unguided')} | {us(c, 'guided')} | "
                f"{'' if change is None else f'{change:.1e}'} |"]
    return out


_KERNEL_HEADER = ("| device | XLA_FLAGS | program | wall ms | kernels (per evaluation) | copies | busy ms | span ms | "
                  "gap ms | median kernel us | provenance |", "|---|---|---|---|---|---|---|---|---|---|---|")


def _kernel_rows(device: str, flags: str, programs: dict, prov: str) -> list[str]:
    """Section 9's table lines of benchmarks.kernel_profile's traced programs."""
    return [f"| {device} | `{flags or 'default'}` | {name} | {q['wall_ms']:.2f} | "
            f"{q['kernels']:.0f} ({q['kernels_per_evaluation']:.1f}) | {q['memcpy']:.1f} | "
            f"{q['busy_ms']:.2f} | {q['span_ms']:.2f} | {q['gap_ms']:.2f} | "
            f"{q['median_kernel_us']:.1f} | {prov} |" for name, q in programs.items() if q.get("device_trace")]


def _chunk_ms(ms: dict) -> str:
    """latency_breakdown's batch-1 chunk with XLA's blocks and each fused variant it timed."""
    fused = [k.removeprefix("sampler_world") for k in ms if k.startswith("sampler_world_pallas")]
    return (f"ms: sampler {ms['sampler']:.2f} XLA, " + ", ".join(f"{ms['sampler' + f]:.2f} {f[1:]}" for f in fused)
            + f"; with the world inside {ms['sampler_world']:.2f} XLA, "
            + ", ".join(f"{ms['sampler_world' + f]:.2f} {f[1:]}" for f in fused))


def _log_rows(path: pathlib.Path) -> list[tuple[str, dict]]:
    """The rows a benchmark printed: lines `{...}` or `NAME {...}` (Python literals), as (NAME or '', dict)."""
    rows = []
    for line in path.read_text().splitlines():
        name, brace, rest = line.partition("{")
        if brace and " " not in name.strip():
            try:
                rows.append((name.strip(), ast.literal_eval(brace + rest)))
            except (ValueError, SyntaxError):
                continue
    return rows


def _repo_path(path: pathlib.Path) -> str:
    """A record's path as the repository names it: from its `results/` folder on."""
    parts = path.parts
    if "results" not in parts:
        return str(path)
    return "/".join(parts[len(parts) - 1 - parts[::-1].index("results"):])


def _stopped_runs(gpu: pathlib.Path) -> list[str]:
    """Runs stopped by their time limit before they wrote JSON (before benchmarks saved rows as they went):
    `stopped_runs.json` names each log with the run's provenance; the rows are read from the log."""
    manifest = _load(gpu / "stopped_runs.json")
    if not manifest:
        return []
    out = ["Runs stopped at their time limit before writing their JSON (benchmarks save rows as they go since); "
           "the rows they printed, read from their logs:", ""]
    for run in manifest["runs"]:
        rows = _log_rows(gpu / run["log"])
        prov = (f"{run['device']}, JAX {run['jax']}, commit {run['commit']}, {run['date']}; command: "
                f"`{run['command']}`, stopped after {run['stopped_after_s']} s; log `{_repo_path(gpu / run['log'])}`")
        if run["benchmark"] == "fused_blocks":
            out += [f"One block as above. {prov}", ""] + _block_table([r for _, r in rows]) + [""]
        elif run["benchmark"] == "latency_breakdown":
            (_, ms), *_ = rows
            out += [f"Batch-1 chunk, {_chunk_ms(ms)}; the 10-evaluation scans {ms['unguided']:.2f} unguided, "
                    f"{ms['guided']:.2f} guided (XLA). {prov}", ""]
        elif run["benchmark"] == "kernel_profile":
            out += [f"Batch-1 scans on the device (section 9's table). {prov}", "",
                    *_KERNEL_HEADER, *_kernel_rows(run["device"].removeprefix("gpu:").removesuffix(" x1"), "",
                                                   dict(rows), "the log above"), ""]
        else:
            raise ValueError(f"stopped_runs.json: benchmark must be fused_blocks, latency_breakdown or "
                             f"kernel_profile; got {run['benchmark']!r}")
    return out


def _fused_section(gpu: pathlib.Path, cpu: pathlib.Path, breakdowns: list) -> list[str]:
    """Section 10: the fused Pallas blocks (`models.fused`) against XLA's, per block and in the whole chunk."""
    blocks = [r for r in (_load(f) for d in (gpu, cpu) for f in sorted(d.glob("fused_blocks*.json"))) if r]
    guided = [r for r in (_load(f) for pattern in ("bench_guidance_pallas*.json", "bench_guidance_xla*.json")
                          for f in sorted(gpu.glob(pattern))) if r]
    chunks = [r for r in breakdowns if any(k.startswith("sampler_world_pallas") for k in r["ms_per_chunk"])]
    stopped = _stopped_runs(gpu)
    if not (blocks or guided or chunks or stopped):
        return []
    out = ["## 10. Fused Pallas blocks (`models.fused`, `--kernels pallas`, since removed)", "",
           "Measured before the fused path was removed for being slower than XLA at every batch (the "
           "module, its flag and `benchmarks.fused_blocks` no longer exist; the records keep the numbers). "
           "Each DiT block one Triton kernel (one program per sample, or with `_rows16` one per 16 query rows) "
           "and its token pullback another, against the same block as XLA compiles it.", ""]
    for r in blocks:
        b = r["block"]
        out += [f"One block ({b['tokens']} tokens, width {b['width']}, {b['heads']} heads, MLP {b['hidden']}), "
                f"applied {r['applications']} times in a scan, us per application; `guided` = forward + pullback "
                f"(`python -m benchmarks.fused_blocks`). {_prov(r)}", ""]
        out += _block_table(r["rows"]) + [""]
    for g in guided:
        # Records from before the fused path was removed name their blocks by `kernels`; later ones by `attention`.
        kernels = g.get("kernels", "xla")
        which = ("with XLA's blocks (`--kernels xla`), the baseline for the fused ones" if kernels == "xla"
                 else f"with the fused blocks (`--kernels {kernels}`)")
        out += [f"The guidance benchmark {which}. " + _prov(g), ""]
        if g["overhead"]:
            out += overhead_table(g) + [""]
        if g["latency"]:
            out += [f"Whole FBFM chunk at batch 1 {which.split(',')[0]}: " + ", ".join(
                f"{r['arch']} {r['ms_per_chunk']:.2f} ms ({r['evaluations']} evaluations)" for r in g["latency"]), ""]
    for r in chunks:
        out += [f"Batch-1 chunk on {r['device']} (commit {r['provenance']['commit'].split()[0]}), "
                f"{_chunk_ms(r['ms_per_chunk'])}.", ""]
    return out + stopped


_LAYOUTS = {"": "default", "_tokens": "tokens", "_heads": "heads", "_reduce": "reduce"}  # suffix -> layout


def _layout_name(sfx: str, r: dict) -> str:
    """The plain scan's layout is the backend's default one (`default_attention`; "tokens" before the key)."""
    return f"{r['provenance'].get('default_attention', 'tokens')} (default)" if sfx == "" else _LAYOUTS[sfx]


def _layouts_section(gpu: pathlib.Path, breakdowns: list) -> list[str]:
    """Section 11: the blocks' attention layouts (`models.layers.ATTENTION`) in the chunk and the scans."""
    other = {"sampler_world" + sfx for sfx in _LAYOUTS if sfx}  # a record that timed another layout's chunk
    chunks = [r for r in breakdowns if other & set(r["ms_per_chunk"])]
    guided = [r for r in (_load(f) for pattern in ("bench_guidance_stagewise_*.json", "bench_guidance_layout_*.json")
                          for f in sorted(gpu.glob(pattern))) if r]
    counts = [r for r in (_load(f) for f in sorted(gpu.glob("hlo_counts*.json"))) if r]
    if not (chunks or guided or counts):
        return []
    out = ["## 11. Attention layouts (`DiTBlock.attention`, `--kernels xla_tokens` / `xla_heads` / `xla_reduce`)", "",
           "The same blocks with their two attention contractions written three ways for XLA: `tokens` (einsums "
           "over [..., n, heads, d], XLA transposes the operands), `heads` (q, k, v transposed once to heads-first) "
           "and `reduce` (broadcast products summed in one fusion each, no GEMM). "
           "`python -m benchmarks.latency_breakdown --variants plain,_tokens,_heads,_reduce` (the plain scan: the "
           "backend's default layout, `tokens` in records before commit 788fbf6, heads-first on a GPU since).", ""]
    for r in chunks:
        ms = r["ms_per_chunk"]
        out += [f"{_prov(r)}", "", "| layout | batch-1 chunk ms (sampler) | with the world inside ms |",
                "|---|---|---|"]
        out += [f"| {_layout_name(sfx, r)} | {ms['sampler' + sfx]:.2f} | {ms['sampler_world' + sfx]:.2f} |"
                for sfx in _LAYOUTS if "sampler_world" + sfx in ms]
        scans = []
        for batch, v in r.get("variants_ms_per_chunk", {}).items():
            change = r.get("variants_max_abs_change", {}).get(batch, {})
            for sfx in _LAYOUTS:
                if "guided" + sfx in v and "unguided" + sfx in v:
                    c = change.get("guided" + sfx)
                    u, g = v['unguided' + sfx], v['guided' + sfx]
                    scans += [f"| {batch} | {_layout_name(sfx, r)} | {u:.2f} | {g:.2f} | {g / u:.2f} | "
                              f"{'' if c is None else f'{c:.1e}'} |"]
        out += [""]
        if not scans:  # a record that timed the batch-1 chunk only
            continue
        out += ["The 10-evaluation scans (joint model), ms per chunk:", "",
                "| batch | layout | unguided ms | guided ms | guided / unguided | guided: largest change vs default |",
                "|---|---|---|---|---|---|"] + scans + [""]
        if "gpu" in r["provenance"]["device"]:
            out += ["On a GPU the largest change is far above the layout's rounding on the CPU (1e-5 at batch 64): "
                    "float32 matmuls there run at JAX's default precision, which allows TF32 on an H100 "
                    "(https://docs.jax.dev/en/latest/201/precision.html), so a reordered contraction rounds "
                    "at about 1e-3 (the batch-1 row), and the guided scans, pulled toward random targets, can "
                    "amplify that in their least stable samples; not separated by a run at `highest` precision.", ""]
    for r in counts:
        progs = r["programs"]
        out += [f"What XLA compiles each 10-evaluation scan into at batch {r['batch']} on {r['device']} "
                f"(`python -m benchmarks.hlo_counts`; {_prov(r)}):", "",
                "| program | fusions | dots | transposes | cuBLAS calls |", "|---|---|---|---|---|"]
        default = r["provenance"].get("default_attention", "tokens")
        out += [f"| {name}{'' if '_' in name else f' ({default})'} | {c['fusions']} | {c['dots']} | "
                f"{c['transposes']} | {sum(c.get('custom_call_targets', {}).values())} |" for name, c in progs.items()]
        out += [""]
    for g in guided:
        archs = sorted({row["arch"] for row in g["overhead"]})
        out += [f"Guided / unguided of the {' and '.join(archs)} model{'s' if len(archs) > 1 else ''} with "
                f"`--kernels {g['kernels']}`. {_prov(g)}", ""]
        out += overhead_table(g) + [""]
    return out


def _reference_table(ref: dict) -> list[str]:
    """Section 2's table: our traced sweep against the reference structure's static one."""
    return [f"Batch {ref['batch']}, one 10-step guided chunk of the joint model.", "",
            "| | ours (traced) | reference (static) |", "|---|---|---|",
            f"| compiles for 5 delays x 3 modes | {ref['ours_compiles']} | {ref['reference_compiles']} |",
            f"| wall time of that sweep (compile included), s | {ref['ours_sweep_wall_s']:.1f} | "
            f"{ref['reference_sweep_wall_s']:.1f} |",
            f"| ms per chunk, compiled | {ref['ours_ms_per_chunk']:.2f} | {ref['reference_ms_per_chunk']:.2f} |",
            "", f"Sweep speed-up {ref['sweep_speedup']:.1f}x; per-chunk speed-up "
            f"{ref['per_chunk_speedup']:.2f}x (XLA batches vmap(vjp) as well as a batched vjp: the gain is "
            "the compiles).", ""]


def performance_page(gpu: pathlib.Path, cpu: pathlib.Path, plot: pathlib.Path | None = None) -> str:
    """docs/performance.md from the benchmark records of `gpu` and `cpu`; writes the scaling plot to `plot`."""
    g, c = _load(gpu / "bench_guidance.json"), _load(gpu / "bench_closed_loop.json")
    cp = _load(gpu / "bench_closed_loop_precision.json")
    gc, cc = _load(cpu / "guidance.json"), _load(cpu / "closed_loop.json")
    profiles = [r for r in (_load(gpu / "profile.json"), _load(cpu / "profile.json")) if r]
    out = ["# Performance", "",
           "Generated by `python -m benchmarks.report` from the JSON files named below; rerun the commands to refresh.",
           "Sections 1 to 6 time the shipped push models (flat layout, `benchmarks.common.default_model`); the "
           "transformer models they replaced were timed in `bench_guidance_step_models.json` and "
           "`bench_closed_loop_step_models.json`, and sections 8 to 11 (one row per record) are mostly of those.",
           ""]
    if g and plot is not None:
        plot_scaling(g, c, plot)
    if g:
        out += ["## 1. Guidance overhead (one solver evaluation, 10-step scans)", "", _prov(g), ""]
        out += overhead_table(g) + ["", "![batch scaling](batch_scaling.png)", ""]
        if g.get("reference"):
            out += ["## 2. Against RTC's reference structure (per-sample vmap of vjp, static settings)", ""]
            out += _reference_table(g["reference"])
        out += ["## 3. Real-time latency: one whole FBFM chunk at batch 1", "",
                "| model | solver steps | model evaluations (Jacobian reuse in between) | ms per chunk | "
                "ms per guided evaluation |", "|---|---|---|---|---|"]
        out += [f"| {r['arch']} | {r.get('solver_steps', r['evaluations'])} | {r['evaluations']} | "
                f"{r['ms_per_chunk']:.2f} | {r['ms_per_guided_eval']:.3f} |" for r in g["latency"]] + [""]
    if c:
        out += ["## 4. Closed-loop throughput of the whole eval program (push, joint, FBFM)", "", _prov(c), "",
                "| episodes | run s (compile excluded) | compile s | environment steps / s |", "|---|---|---|---|"]
        out += [f"| {r['episodes']} | {r['run_s']:.2f} | {r['compile_s']:.1f} | {r['env_steps_per_s']:,.0f} |"
                for r in c["throughput"]]
        ps = c["paper_sized"]
        out += ["", f"Paper-sized evaluation (3 methods x {ps['episodes_per_method']} episodes x {ps['steps']} steps, "
                f"push_sequence stretched to {ps['steps']} steps): **{ps['run_s']:.2f} s** excluding a "
                f"{ps['compile_s']:.0f} s compile, {ps['env_steps_per_s']:,.0f} environment steps / s; peak device "
                f"memory {ps['peak_memory_bytes'] / 2**30:.2f} GiB.", ""]
    if cp:
        r = cp["precision"]
        out += ["bf16 against float32 in the closed loop (push, joint, FBFM, same episodes): success "
                f"{r['float32_success']:.3f} (f32) vs {r['bfloat16_success']:.3f} (bf16), {r['discordant']} discordant "
                f"episodes, exact McNemar p = {r['mcnemar_p']:.3f}; run time {r['float32_run_s']:.2f} s vs "
                f"{r['bfloat16_run_s']:.2f} s for {r['episodes']} episodes. " + _prov(cp), ""]
    if c or cc:
        out += ["## 5. Compile time and memory of the evaluation program", "",
                "Peak device memory is the allocator's high-water mark (the CPU reports none); program memory is "
                "XLA's memory analysis of the compiled program (arguments + outputs + temporaries).", "",
                "| device | program | compile s | peak device memory | program memory |", "|---|---|---|---|---|"]
        for rec in (r for r in (c, cc) if r):
            out += _compile_rows(rec)
        ab = [(f, r) for f, r in ((f, _load(f)) for f in sorted(cpu.glob("closed_loop_compile_*.json"))) if r]
        ab.sort(key=lambda fr: fr[1]["provenance"]["date"])
        if ab:
            out += ["", "Before and after the hand-off shares one loop with the transitions after the solve (fewer "
                    "copies of MuJoCo's step in the program; the outputs bitwise unchanged):", "",
                    "| record | program | compile s | run s | provenance |", "|---|---|---|---|---|"]
            out += [f"| {f.stem} | push, joint, {t['episodes']} episodes | {t['compile_s']:.1f} | {t['run_s']:.2f} | "
                    f"{_prov(r)} |" for f, r in ab for t in r.get("throughput", [])]
        out += [""]
    if g:
        out += ["## 6. Precision: bf16 model compute, float32 guidance scalars", "",
                "| model | batch | f32 ms / eval | bf16 ms / eval | speed-up | RMS change of the guided chunk "
                "(states / actions, normalised units) |", "|---|---|---|---|---|---|"]
        out += [f"| {r['arch']} | {r['batch']} | {r['float32_ms_per_eval']:.3f} | {r['bfloat16_ms_per_eval']:.3f} | "
                f"{r['speedup']:.2f} | {r['rms_change_states']:.4f} / {r['rms_change_actions']:.4f} (of RMS "
                f"{r['rms_states']:.2f} / {r['rms_actions']:.2f}) |" for r in g["precision"]] + [""]
    # Every latency_breakdown*.json of each directory (other flags, other variants), GPU first.
    breakdowns = [r for r in (_load(f) for d in (gpu, cpu) for f in sorted(d.glob("latency_breakdown*.json"))) if r]
    if profiles:
        out += ["## 7. Profile: XLA's cost model of one unguided and one guided evaluation", "",
                "The compiled programs' own flop and byte counts (`compiled.cost_analysis()`), next to their "
                "measured times on the same backend. Their guided / unguided ratios are the floor a timing can "
                "approach; the GPU ratios of section 1 are to be read against them.", ""]
        for pr in profiles:
            out += [_prov(pr), "", "| model | batch | flops ratio | bytes ratio | time ratio | guided ms | "
                    "remat(dots): flops / bytes / time ratio |", "|---|---|---|---|---|---|---|"]
            out += [f"| {r['arch']} | {r['batch']} | {r['flops_ratio']:.2f} | {r['bytes_ratio']:.2f} | "
                    f"{r['time_ratio']:.2f} | {r['guided_ms']:.3f} | {r['remat_dots_flops_ratio']:.2f} / "
                    f"{r['remat_dots_bytes_ratio']:.2f} / {r['remat_dots_time_ratio']:.2f} |" for r in pr["profile"]]
            out += [""] + _dispatch_note(pr, breakdowns)
    if breakdowns:
        out += ["## 8. Latency breakdown: one batch-1 chunk, layer by layer (joint model, 10 evaluations)", "",
                "`python -m benchmarks.latency_breakdown`: a scan of the native field, a scan of the guided "
                "field, the sampler without a world and the sampler with the world executed inside the scan. "
                "The gaps between columns are what each layer costs.", "",
                "| record | device | XLA_FLAGS | unguided ms | guided ms | sampler ms | sampler + world ms | "
                "the same, model every 2nd step (reuse) ms | provenance |",
                "|---|---|---|---|---|---|---|---|---|"]
        for r in breakdowns:
            ms = r["ms_per_chunk"]
            reuse = f"{ms['sampler_world_reuse2']:.2f}" if "sampler_world_reuse2" in ms else ""
            out += [f"| {pathlib.Path(r['_file']).stem} | {r['device']} | `{r['xla_flags'] or 'default'}` | "
                    f"{ms['unguided']:.2f} | {ms['guided']:.2f} | {ms['sampler']:.2f} | {ms['sampler_world']:.2f} | "
                    f"{reuse} | {_prov(r)} |"]
        out += [""]
        variant_lines = [
            f"- batch {batch} on {r['device']} (commit {r['provenance']['commit'].split()[0]}): "
            + ", ".join(f"{n} {v[n]:.2f} / unguided{n[6:]} {v['unguided' + n[6:]]:.2f}"
                        for n in v if n.startswith("guided"))
            for r in breakdowns for batch, v in r.get("variants_ms_per_chunk", {}).items()]
        if variant_lines:
            out += ["Candidate optimisations of the 10-evaluation scans, ms per chunk, guided / unguided (`_unroll`: "
                    "the scan fully unrolled, `_fused`: one matmul for all adaLN modulations; `_lean` (records before "
                    "2026-12-14): GELU and softmax with hand-written derivatives, `_autodiff` (later records, where "
                    "those are the default): with JAX's own; `_pallas`: the fused Pallas blocks of `models.fused`, "
                    "`_pallas_rows16` the same in row tiles of 16, section 10; `_tokens` / `_heads` / `_reduce`: the "
                    "attention layouts, section 11):", ""] + variant_lines + [""]
    all_profiles = [r for r in (_load(f) for f in sorted(gpu.glob("kernel_profile*.json"))) if r]
    kernel_profiles = [r for r in all_profiles if r.get("batch", 1) == 1]
    large_batch = [r for r in all_profiles if r.get("batch", 1) > 1]
    if kernel_profiles:
        out += ["## 9. Kernel profile: the batch-1 programs on the device", "",
                "`python -m benchmarks.kernel_profile` (under the XLA_FLAGS named): each program traced with "
                "`jax.profiler`; per run, the kernels launched, the time the device computed (the union of the "
                "kernel intervals), the device span of the run and the idle gaps inside it; the wall time is "
                "measured untraced.", "",
                *_KERNEL_HEADER]
        for r in kernel_profiles:
            out += _kernel_rows(r["device"], r["xla_flags"], r["programs"], _prov(r))
        out += [""]
        by_flags = {r["xla_flags"].strip(): r for r in kernel_profiles}
        base, no_cb = by_flags.get(""), by_flags.get("--xla_gpu_enable_command_buffer=")
        for r in kernel_profiles:
            q = r["programs"].get("guided", {})
            # Inside a command buffer (CUDA graph) kernels carry the buffer's name: read the ops from a run without.
            if q.get("device_trace") and r is no_cb:
                covered = sum(t["share"] for t in q["top"])
                out += [f"Where the guided scan's kernel time goes on {r['device']} (command buffers off, so kernels "
                        f"keep their op names; op, launches per run, mean us, share): " + "; ".join(
                            f"`{t['op']}` {t['per_run']:.0f} x {t['mean_us']:.1f} ({100 * t['share']:.1f}%)"
                            for t in q["top"]) + f". These {len(q['top'])} largest ops hold "
                        f"{100 * covered:.0f}% of the kernel time.", ""]
                if q.get("kinds"):
                    out += ["By kind of kernel (numeric suffixes stripped; launches per run, share): " + "; ".join(
                        f"`{k['kind']}` {k['per_run']:.0f} ({100 * k['share']:.0f}%)" for k in q["kinds"]) + ".", ""]
        if base and base["programs"].get("chunk", {}).get("device_trace"):
            c = base["programs"]["chunk"]
            line = (f"Reading, on {base['device']} with default flags: the whole FBFM chunk launches "
                    f"{c['kernels']:.0f} kernels ({c['kernels_per_evaluation']:.0f} per solver evaluation, median "
                    f"{c['median_kernel_us']:.1f} "
                    f"us each); the device computes for {c['busy_ms']:.2f} ms of the {c['wall_ms']:.2f} ms wall time "
                    f"({100 * c['busy_ms'] / c['wall_ms']:.0f}%), the rest is launch and dependency latency between "
                    f"kernels.")
            if no_cb and no_cb["programs"].get("chunk", {}).get("device_trace"):
                line += (f" Without command buffers the same chunk takes "
                         f"{no_cb['programs']['chunk']['wall_ms']:.2f} ms: "
                         f"XLA's CUDA graphs already remove most of the per-launch host cost.")
            out += [line, ""]
    for r in large_batch:
        progs = {n: q for n, q in r["programs"].items() if q.get("device_trace")}
        if not progs:
            continue
        out += [f"At batch {r['batch']} on {r['device']} (`{r['xla_flags'] or 'default'}`; {_prov(r)}): "
                + "; ".join(f"{n} {q['wall_ms']:.2f} ms wall, {q['busy_ms']:.2f} ms busy, {q['kernels']:.0f} kernels"
                            for n, q in progs.items()) + ".", ""]
        for n, q in progs.items():
            if q.get("kinds"):
                out += [f"{n}, by kind (launches per run, share of kernel time): " + "; ".join(
                    f"`{k['kind']}` {k['per_run']:.0f} ({100 * k['share']:.0f}%)" for k in q["kinds"]) + ".", ""]
        out += _excess_table(r)
    if gc or cc:
        out += ["## CPU figures (this project's 2-core development machine)", ""]
        if gc:
            out += [_prov(gc), ""] + overhead_table(gc) + [""]
            out += ["Latency at batch 1: " + ", ".join(f"{r['arch']} {r['ms_per_chunk']:.1f} ms per chunk"
                                                         for r in gc["latency"]), ""]
        if cc:
            out += [_prov(cc), "", "| episodes | run s | compile s | environment steps / s |", "|---|---|---|---|"]
            out += [f"| {r['episodes']} | {r['run_s']:.2f} | {r['compile_s']:.1f} | {r['env_steps_per_s']:,.0f} |"
                    for r in cc["throughput"]] + [""]
    for r in (_load(f) for f in sorted(cpu.glob("guidance_reference*.json"))):
        if r and r.get("reference"):
            out += ["Section 2's comparison on the CPU. " + _prov(r), ""] + _reference_table(r["reference"])
    out += _fused_section(gpu, cpu, breakdowns)
    out += _layouts_section(gpu, breakdowns)
    lean = [r for r in (_load(f) for d in (gpu, cpu) for f in sorted(d.glob("lean_vjp*.json"))) if r]
    if lean:
        out += ["## The hand-written GELU / softmax derivatives in the closed loop", "",
                "`python -m benchmarks.lean_vjp`: the same `fbfm eval` with `DiTBlock.lean_vjp` on (the default) and "
                "off (JAX's derivatives), paired episode by episode.", "",
                "| task / arch | method | kp | episodes | JAX's derivatives | hand-written | "
                "only hand-written solved | "
                "only JAX's solved | exact McNemar p | provenance |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in lean:
            c = r["comparison"]
            out += [f"| {c['cell']} | {r['method']} | {r['kp']:g} | {c['episodes']} | {c['a']['rate']:.3f} | "
                    f"{c['b']['rate']:.3f} | {c['b_only']} | {c['a_only']} | {c['p_value']:.3g} | {_prov(r)} |"]
        out += [""]
    return "\n".join(out) + "\n"


def generate(root: pathlib.Path = ROOT, plot: bool = False) -> dict[pathlib.Path, str]:
    """Every generated file and its text: the four pages and the README with its headline block."""
    results, docs = root / "results", root / "docs"
    bench = results / "benchmarks"
    pages = {
        docs / "findings.md": report_docs.findings_page(results) + "\n",
        docs / "performance.md": performance_page(bench / "gpu", bench / "cpu",
                                                  docs / "batch_scaling.png" if plot else None),
        docs / "training.md": report_docs.training_page(results, root / "checkpoints" / "manifest.json") + "\n",
    }
    named = {f"docs/{p.name}": t for p, t in pages.items()}
    pages[docs / "results_index.md"] = report_docs.index_page(results, named) + "\n"
    readme = root / "README.md"
    pages[readme] = report_docs.with_headline(readme.read_text(), results)
    return pages


def stale(root: pathlib.Path = ROOT) -> list[pathlib.Path]:
    """The generated files whose committed text differs from what the generator writes now."""
    return [p for p, text in generate(root).items() if not p.is_file() or p.read_text() != text]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="exit 1 if any generated file is stale; write nothing")
    a = p.parse_args(argv)
    if a.check:
        old = stale(ROOT)
        for path in old:
            print(f"stale: {path.relative_to(ROOT)} (run `python -m benchmarks.report`)", file=sys.stderr)
        return 1 if old else 0
    DOCS.mkdir(exist_ok=True)
    for path, text in generate(plot=True).items():
        path.write_text(text)
        print(f"wrote {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
