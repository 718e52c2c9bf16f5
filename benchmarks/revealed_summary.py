"""The revealed-only arms beside their controls: synchronous success, FBFM's paired gap to RTC under the lockstep
and the state clock, and the kicked coupling screen's oracle ratios (campaign results/revealed).

    python -m benchmarks.revealed_summary [--root results/revealed]

Each arm of ARMS is read from its evaluation records `<its root>/<run>.json`, `<run>_state_clock.json` and
`<run>_t0.json` (temperature 0; the last two where they exist) and its coupling records
`results/coupling/<task>_<arch>_<screen>_kicked{,_state_clock}.json`; the controls come from the splice campaign
(results/splice), the headline (results/headline) and the replaced flat GPU models (results/flat_gpu) the same
way. Writes `revealed_gap.json` (the table, each gap
with its 95% interval from the paired outcomes) and `revealed_gap.png` into `--root`.
"""

from __future__ import annotations

import argparse
import json
import pathlib

from benchmarks.splice_summary import paired_gap, write_summary

# run -> (task, recipe in words, evaluation root, coupling screen name); controls first
ARMS = {
    "sm_f25": ("ball_stop", "observed windows, stale prefix (control)", "results/splice", "gs_sm_f25"),
    "cpu_ocr": ("ball_stop", "observed windows, calm prefix, revealed-only", "results/revealed", "rv_cpu_ocr"),
    "p_f50": ("push", "push recipe (control)", "results/splice", "gs_p_f50"),
    "cpu_po": ("push", "push plus observed windows, calm prefix, revealed-only", "results/revealed", "rv_cpu_po"),
    "cpu_po_seed2": ("push", "cpu_po on fresh episodes (seed 2)", "results/revealed", "rv_cpu_po_seed2"),
    "cpu_pop": ("push", "cpu_po without revealed-only", "results/revealed", "rv_cpu_pop"),
    "cpu_pot": ("push", "cpu_po without the measured input", "results/revealed", "rv_cpu_pot"),
    "cpu_bok": ("ball_stop", "cpu_ocr plus calm forks a quarter kicked, half the contexts spliced", "results/revealed",
                "rv_cpu_bok"),
    "gpu_eval_push_sequence_stagewise": ("push_sequence", "the step-layout model gpu_ssqa replaces (control)",
                                         "results/step_gpu", "none"),
    "cpu_sqo": ("push_sequence", "cpu_po's recipe", "results/revealed", "rv_cpu_sqo"),
    "gpu_eval_push_joint": ("push", "the flat joint model gpu_jpm replaces, push recipe (control)",
                            "results/flat_gpu", "none"),
    "gpu_jpo": ("push", "joint, cpu_po's data, told o, revealed-only (H100-trained)", "results/revealed", "none"),
    "gpu_jpm": ("push", "gpu_jpo with the joint flow reading the measured slots (H100-trained)", "results/revealed",
                "rv_gpu_jpm"),
    "gpu_jpm_seed2": ("push", "gpu_jpm on fresh episodes (seed 2)", "results/revealed", "none"),
    "cpu_jpm": ("push", "gpu_jpm's recipe trained on one CPU core", "results/revealed", "none"),
    "gpu_eval_ball_stop_stagewise": ("ball_stop", "the shipped flat stage-wise model, earlier recipe (control)",
                                     "results/headline", "none"),
    "gpu_bps": ("ball_stop", "cpu_po's recipe on ball_stop sets built as push's (H100-trained)", "results/revealed",
                "rv_gpu_bps"),
    "gpu_bpo": ("ball_stop", "gpu_bps with half the contexts spliced (H100-trained)", "results/revealed", "none"),
    "cpu_eval_ball_stop_joint": ("ball_stop", "the shipped flat joint model, earlier recipe (control)",
                                 "results/headline", "none"),
    "gpu_jbo": ("ball_stop", "joint on gpu_bps's data, told o, revealed-only (H100-trained)", "results/revealed",
                "rv_gpu_jbo"),
    "gpu_jbm": ("ball_stop", "gpu_jbo with the joint flow reading the measured slots (H100-trained)",
                "results/revealed", "rv_gpu_jbm"),
    "gpu_jbmo": ("ball_stop", "gpu_jbm without the kicked forks (H100-trained)", "results/revealed", "rv_gpu_jbmo"),
    "gpu_jpma": ("push", "gpu_jpm with --revealed-actions (H200-trained)", "results/revealed", "rv_gpu_jpma"),
    "gpu_jpma_seed2": ("push", "gpu_jpma on fresh episodes (seed 2)", "results/revealed", "none"),
    "cpu_jpma": ("push", "gpu_jpma's recipe trained on one CPU core", "results/revealed", "none"),
    "cpu_jpmah05": ("push", "cpu_jpma with --history-noise 0.5", "results/revealed", "none"),
    "cpu_jpmah1": ("push", "cpu_jpma with --history-noise 1", "results/revealed", "none"),
    "gpu_jbw": ("ball_stop", "gpu_jbca at width 384 (H200-trained)", "results/revealed", "none"),
    "gpu_jbw25": ("ball_stop", "gpu_jbw with a quarter of the forks observed windows (H200-trained)",
                  "results/revealed", "none"),
    "gpu_jbra": ("ball_stop", "gpu_jbmo with --revealed-actions (H200-trained)", "results/revealed", "none"),
    "gpu_jbc": ("ball_stop", "joint measured on cpu_ocr's set (calm forks, observed windows; H200-trained)",
                "results/revealed", "none"),
    "gpu_jbca": ("ball_stop", "gpu_jbc with --revealed-actions (H200-trained)", "results/revealed", "none"),
    "gpu_eval_push_sequence_joint": ("push_sequence", "the step-layout joint model gpu_jsqm replaces (control)",
                                     "results/step_gpu", "none"),
    "gpu_jsqm": ("push_sequence", "gpu_jpm's recipe on push_sequence (H200-trained)", "results/revealed",
                 "rv_gpu_jsqm"),
    "gpu_jsqm_seed2": ("push_sequence", "gpu_jsqm on fresh episodes (seed 2)", "results/revealed", "none"),
    "cpu_jsqm": ("push_sequence", "gpu_jsqm's recipe on both CPU cores, 100k steps", "results/revealed", "none"),
    "gpu_ssqm": ("push_sequence", "cpu_po's stage-wise recipe on gpu_jsqm's sets (H200-trained)", "results/revealed",
                 "none"),
    "gpu_ssqa": ("push_sequence", "gpu_ssqm with --revealed-actions (H100-trained)", "results/revealed",
                 "rv_gpu_ssqa"),
    "gpu_ssqa_seed2": ("push_sequence", "gpu_ssqa on fresh episodes (seed 2)", "results/revealed", "none"),
    "cpu_ssqa": ("push_sequence", "gpu_ssqa's recipe trained on one CPU core", "results/revealed", "none"),
    "cpu_ssqb": ("push_sequence", "gpu_ssqa's recipe on both CPU cores, 140k steps", "results/revealed", "none"),
    "gpu_spo2": ("push", "cpu_po's recipe on an H100 (134k steps)", "results/revealed", "none"),
    "gpu_spoa": ("push", "gpu_spo2 with --revealed-actions (H100-trained)", "results/revealed", "rv_gpu_spoa"),
    "gpu_spoa_seed2": ("push", "gpu_spoa on fresh episodes (seed 2)", "results/revealed", "none"),
    "gpu_sbwa": ("ball_stop", "stage-wise, width 384, on gpu_jbw25's set, --revealed-actions (H100-trained)",
                 "results/revealed", "none"),
}
COUPLING = pathlib.Path("results/coupling")


def _gap(rows: dict, method: str) -> dict:
    """`method`'s paired gaps to RTC and to NONE, each with its 95% half-width and exact McNemar p."""
    if method not in rows:  # a control evaluated without this method
        return {}
    r, out = rows[method], {}
    for base in ("rtc", "none"):
        if r.get(f"vs_{base}_wins") is None:
            continue
        gap, half = paired_gap(r[f"vs_{base}_wins"], r[f"vs_{base}_losses"], r["episodes"])
        out |= {f"minus_{base}": gap, f"minus_{base}_ci95": half, f"vs_{base}_p": r[f"vs_{base}_p"]}
    return out


def _eval(path: pathlib.Path) -> dict | None:
    if not path.is_file():
        return None
    return {r["method"]: r for r in json.loads(path.read_text())["rows"]}


def _coupling(path: pathlib.Path) -> dict | None:
    if not path.is_file():
        return None
    cell = json.loads(path.read_text())["cells"][0]
    out = {k: cell[k] for k in ("fbfm_over_rtc", "fbfm_instant_over_rtc", "fbfm_out_of_range_fraction")}
    if "oracle_distance_exact_context" in cell:  # a stage-wise ceiling: a joint flow has no context to set right
        out["exact_context_over_rtc"] = cell["oracle_distance_exact_context"] / cell["oracle_distance"]["rtc"]
    return out


def summarise(arms: dict = ARMS, coupling: pathlib.Path = COUPLING) -> list[dict]:
    table = []
    for run, (task, recipe, root, screen) in arms.items():
        lock = _eval(pathlib.Path(root) / f"{run}.json")
        if lock is None:
            continue
        arch = next(iter(lock.values()))["arch"]
        entry = {"run": run, "task": task, "arch": arch, "recipe": recipe,
                 **{f"{m}_success": lock[m]["success"] for m in lock},
                 "fbfm_clipped_fraction": lock["fbfm"]["clipped_fraction"],
                 **{f"fbfm_{k}": v for k, v in _gap(lock, "fbfm").items()},
                 **{f"fbfm_own_context_{k}": v for k, v in _gap(lock, "fbfm_own_context").items()}}
        state = _eval(pathlib.Path(root) / f"{run}_state_clock.json")
        if state is not None:
            entry |= {"state_clock_rtc_success": state["rtc"]["success"],
                      "state_clock_fbfm_success": state["fbfm"]["success"],
                      "state_clock_fbfm_clipped_fraction": state["fbfm"]["clipped_fraction"],
                      **{f"state_clock_fbfm_{k}": v for k, v in _gap(state, "fbfm").items()}}
        cold = _eval(pathlib.Path(root) / f"{run}_t0.json")  # temperature 0: the flow from the noise's mean
        if cold is not None:
            entry |= {f"t0_{m}_success": cold[m]["success"] for m in cold} | {
                "t0_fbfm_clipped_fraction": cold["fbfm"]["clipped_fraction"],
                **{f"t0_fbfm_{k}": v for k, v in _gap(cold, "fbfm").items()}}
        for clock, suffix in (("lockstep", ""), ("state_clock", "_state_clock")):
            screen_rec = _coupling(coupling / f"{task}_{arch}_{screen}_kicked{suffix}.json")
            if screen_rec is not None:
                entry |= {f"{clock}_{k}": v for k, v in screen_rec.items()}
        table.append(entry)
    return table


def plot(table: list[dict], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_gap, ax_ratio) = plt.subplots(1, 2, figsize=(11, 4))
    x = range(len(table))
    for shift, clock, label in ((-0.12, "", "lockstep clock"), (0.12, "state_clock_", "state clock")):
        ok = [i for i, r in enumerate(table) if f"{clock}fbfm_minus_rtc" in r]
        ax_gap.errorbar([i + shift for i in ok], [100 * table[i][f"{clock}fbfm_minus_rtc"] for i in ok],
                        yerr=[100 * table[i][f"{clock}fbfm_minus_rtc_ci95"] for i in ok], fmt="o", capsize=3,
                        label=label)
        key = "lockstep_fbfm_over_rtc" if not clock else "state_clock_fbfm_over_rtc"
        ok = [i for i, r in enumerate(table) if key in r]
        ax_ratio.plot([i + shift for i in ok], [table[i][key] for i in ok], "o", label=label)
    ok = [i for i, r in enumerate(table) if "lockstep_fbfm_instant_over_rtc" in r]
    ax_ratio.plot(ok, [table[i]["lockstep_fbfm_instant_over_rtc"] for i in ok], "x", color="grey",
                  label="every observation at once (not runnable)")
    ax_gap.axhline(0, color="grey", lw=0.8)
    ax_ratio.axhline(0.7, color="red", lw=0.8, ls="--", label="issue's bar, 0.7")
    ax_gap.set(ylabel="FBFM - RTC, points (95% interval)", title="Closed loop, 1000 paired episodes, delay 8")
    ax_ratio.set(ylabel="FBFM / RTC oracle distance", title="Coupling screen, kicked launches")
    for ax in (ax_gap, ax_ratio):
        ax.set_xticks(list(x), [r["run"] for r in table], rotation=20)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", default="results/revealed")
    args = parser.parse_args(argv)
    root = pathlib.Path(args.root)
    table = summarise()
    if not table:
        raise SystemExit("no evaluation records of the revealed-only arms or their controls")
    write_summary(root, "revealed_gap", __doc__, "benchmarks.revealed_summary", table, plot)
    for r in table:
        print(f"{r['run']:8s} sync {100 * r['sync_success']:5.1f}  FBFM-RTC {100 * r['fbfm_minus_rtc']:+5.1f} "
              f"+-{100 * r['fbfm_minus_rtc_ci95']:.1f}  ratio {r.get('lockstep_fbfm_over_rtc', float('nan')):.2f} / "
              f"{r.get('state_clock_fbfm_over_rtc', float('nan')):.2f}")
    print(f"wrote {root / 'revealed_gap.json'}, .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
