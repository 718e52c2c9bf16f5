"""The generated pages of docs/ (findings, training, results index) and the README's headline table.

Each page is a pure function of the records under results/ (read by
benchmarks.report_records) and of checkpoints/manifest.json, the same bytes on
every run, so `python -m benchmarks.report --check` can compare them with what
is committed. Narrative that no record holds lives here as template text; the
numbers in it are read from the records.
"""

from __future__ import annotations

import json
import pathlib

from benchmarks.report_records import (
    METHOD_NAMES,
    TASK_ORDER,
    Campaign,
    campaigns,
    cells_of,
    checkpoint_note,
    kind,
    link,
    num,
    p_value,
    paired,
    paired_rows,
    pct,
    provenance,
    rows_of,
    run_section,
    scalar_table,
    shipped,
    span,
)

# The campaign whose evaluations fill the README's headline table; point it at a new one by name.
HEADLINE_CAMPAIGN = "headline"
# What a headline campaign's records cannot say themselves (its runs kept no stores, whose configurations
# would name the checkpoints by hash); shown under its table.
HEADLINE_NOTES = {
    "grid": "The grid ran before the last training stages of ball_stop stage-wise and of both push_sequence "
            "models: those three rows are of their earlier checkpoints (docs/training.md has the shipped ones' "
            "competence).",
}


def _settings(camp: Campaign, runs: list[str]) -> str:
    """The protocol settings every run of the campaign shares, as a clause."""
    cfgs = [camp.runs[r]["config"] for r in runs]
    shared = {k: cfgs[0][k] for k in ("delay", "execution", "num_steps", "solver", "clock", "disturb", "kp")
              if all(k in c and c[k] == cfgs[0][k] for c in cfgs)}
    words = {"delay": "delay {}", "execution": "execution horizon {}", "num_steps": "{} solver steps",
             "solver": "solver {}", "clock": "{} clock", "disturb": "disturbances {}", "kp": "kp = {}"}
    if shared.get("execution") == 0 and "delay" in shared:  # 0 means s = delay (the paper's protocol)
        shared["execution"] = shared["delay"]
    return "".join(f", {words[k].format(num(v) if isinstance(v, float) else v)}" for k, v in shared.items())


def headline_table(root: pathlib.Path, depth: int = 0) -> list[str]:
    """Success per (task, model) and method over the headline campaign's evaluations, one row per cell."""
    camp = Campaign(root, HEADLINE_CAMPAIGN)
    cells, runs, sizes = {}, [], set()
    for run, record in camp.runs.items():
        if kind(record) != "eval":
            continue
        runs.append(run)
        for key, methods in cells_of(record, camp.csv_rows(run) or record["rows"]).items():
            for m in methods:
                if m in cells.get(key, {}):  # two settings of one cell: the table would have to pick one
                    raise ValueError(f"headline campaign {HEADLINE_CAMPAIGN!r}: runs {cells[key][m]['_run']!r} and "
                                     f"{run!r} both evaluate {m} on {key[0]}/{key[1]}; a headline campaign holds "
                                     "each (task, model, method) once")
            cells.setdefault(key, {}).update({m: dict(r, _run=run) for m, r in methods.items()})
            sizes |= {int(float(r["episodes"])) for r in methods.values()}
    methods = [m for m in METHOD_NAMES if any(m in c for c in cells.values())]
    head = ["task", "model"] + [METHOD_NAMES[m] for m in methods] + ["FBFM vs RTC: only FBFM / only RTC (p)"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (task, arch), c in sorted(cells.items(), key=lambda kv: (TASK_ORDER.index(kv[0][0]), kv[0][1])):
        out.append(f"| {task} | {arch} | " + " | ".join(pct(c[m]) if m in c else "" for m in methods)
                   + f" | {paired(c['fbfm'], 'rtc') if 'fbfm' in c else ''} |")
    size = ", ".join(str(s) for s in sorted(sizes))
    note = HEADLINE_NOTES.get(HEADLINE_CAMPAIGN)
    out += ["", f"Success in % of {size} paired episodes with Wilson 95% intervals{_settings(camp, runs)}; records: "
            + ", ".join(link(camp.rel(r), f"{r}.json", depth) for r in runs)
            + f" (provenance in each; all campaigns in "
            f"{link('docs/results_index.md', 'docs/results_index.md', depth)})." + (f" {note}" if note else "")]
    return out


def _kp(root: pathlib.Path) -> str:
    """The state gain(s) the headline campaign's evaluations ran at."""
    records = Campaign(root, HEADLINE_CAMPAIGN).runs.values()
    return ", ".join(sorted({num(r["config"]["kp"]) for r in records if kind(r) == "eval"}))


def grid_reading(root: pathlib.Path) -> list[str]:
    """The grid's reading, every number read from the campaign's records."""
    cells = rows_of(Campaign(root, HEADLINE_CAMPAIGN))
    agents = {k: c for k, c in cells.items() if k[0] != "push_sequence"}
    sync = [float(c["sync"]["success"]) for c in agents.values() if "sync" in c]
    delayed = [float(c[m]["success"]) for c in agents.values() for m in ("none",) if m in c]
    out = []
    if sync and delayed:
        out.append(f"* **The delay is the whole problem.** On push and ball_stop the models succeed in {span(sync)} "
                   f"of episodes synchronously; with the inference delay and no guidance (NONE) in {span(delayed)}.")
    pj = cells.get(("push", "joint"), {})
    if all(m in pj for m in ("none", "rtc", "fbfm")) and \
            float(pj["fbfm"]["state_error"]) < float(pj["rtc"]["state_error"]):
        e = {m: num(pj[m]["state_error"]) for m in ("none", "rtc", "fbfm")}
        out.append(f"* **FBFM does its job inside the chunk.** On push (joint) the first generated state slot's "
                   f"mean squared error against the latent then observed is {e['fbfm']} under FBFM against "
                   f"{e['rtc']} under RTC and {e['none']} under NONE, and the committed prefix is kept as RTC "
                   f"keeps it (prefix error "
                   f"{num(pj['fbfm']['prefix_error'])} against {num(pj['rtc']['prefix_error'])}).")
    tests = {k: c["fbfm"] for k, c in cells.items() if c.get("fbfm", {}).get("vs_rtc_p") not in (None, "")}
    if tests:
        sig = [f"{t}/{a}" for (t, a), r in tests.items() if float(r["vs_rtc_p"]) < 0.05]
        least = min(float(r["vs_rtc_p"]) for r in tests.values())
        out.append("* **FBFM against RTC on outcomes:** " + (
            f"no cell differs at the 5% level (smallest exact McNemar p = {p_value(least)})" if not sig else
            f"the cells that differ at the 5% level: {', '.join(sig)}") + f" (kp = {_kp(root)}).")
    return out + [""]


def gain_reading(root: pathlib.Path) -> list[str]:
    """Per task, the gain the kp search selected and whether it works by saturating the actions."""
    out = []
    for r in Campaign(root, "gain_search").runs.values():
        if r["config"]["param"] != "kp":
            continue
        rows = sorted(r["rows"], key=lambda row: row["value"])
        best, low = max(rows, key=lambda row: row["success"]), rows[0]
        task = r["config"]["task"]
        if best["max_action_norm"] > 2 * low["max_action_norm"]:
            out.append(f"* {task}: the best gain kp = {best['label']} ({100 * best['success']:.1f}%) executes actions "
                       f"of norm up to {num(best['max_action_norm'], 1)} (at kp = {low['label']}: "
                       f"{num(low['max_action_norm'], 2)}), which the environment clips, and its predicted states "
                       f"diverge (state error {num(best['state_error'])}): the gain works as a bang-bang "
                       "correction toward the observed state, the regime the paper's App. E warns about, not as the "
                       "guided field tracking it. The gain was selected on these episodes; the next section "
                       "re-runs it on fresh ones.")
        else:
            calm = [row for row in rows if row["value"] <= 1]
            top = rows[-1]
            out.append(f"* {task}: the search prefers no gain: {span([row['success'] for row in calm])} for "
                       f"kp <= 1, {100 * top['success']:.1f}% at kp = {top['label']}.")
    return out + ["", "The p_z screen: with as many observed state coordinates as committed action coordinates "
                  "(n_A = n_Z) the paper's three rules (one, rms, l1) give the same p_z = 1.", ""]


def paper_table(root: pathlib.Path) -> list[str]:
    """Our figures beside the paper's (the paper's column is quoted from the paper, ours from the records)."""
    kp = Campaign(root, "gain_search").runs.get("kp_push")
    pred = Campaign(root, "prediction").runs.get("ball_collision")
    mech = Campaign(root, "mechanism").runs.get("push")
    out = ["| | paper | here |", "|---|---|---|"]
    if kp:
        top = max(kp["rows"], key=lambda r: r["value"])
        best = max(kp["rows"], key=lambda r: r["success"])
        out += [f"| P_Z screen | P_Z = 1: 0/100, action norms 2.55e7; L1 mass: 73/100 | rules coincide (n_A = n_Z); "
                f"kp = {top['label']} plays the unattenuated role: {top['successes']}/{top['episodes']} on push, max "
                f"action norm {num(top['max_action_norm'], 0)}, state error {num(top['state_error'])} |",
                f"| kp search | best 0.0487, 80% (16/20, screening) | push: best {best['label']}, "
                f"{100 * best['success']:.1f}% ({best['successes']}/{best['episodes']}) |"]
    if pred:
        rows = {r["coverage_slots"]: r for r in pred["rows"]}
        last = max(rows)
        out += [f"| prediction (ball centre) | 173.84 px -> 3.05 px with 30 slots | "
                f"{num(rows[0]['mean_error_cm'], 2)} cm open loop -> {num(rows[last]['mean_error_cm'], 2)} cm with "
                f"{last} slots ({pred['config']['episodes']} episodes); "
                + ", ".join(f"{k} slots {num(v['mean_error_cm'], 2)} cm" for k, v in rows.items() if 0 < k < last)
                + " |"]
    if mech:
        s, j = mech["stagewise"], mech["joint"]
        out += [f"| stage-wise context switch | 7.39x the repeat floor, above it at all 51 steps, AUC ratio 2.52 | "
                f"{num(s['switch_over_bf16_floor'], 1)}x the bf16 repeat floor (an f32 repeat gives "
                f"{num(s['fresh_action_rms_repeat'])}), above it at {s['steps_switch_above_floor']} of "
                f"{len(s['velocity_rms_switch_per_step'])} steps, AUC ratio {num(s['auc_ratio'], 1)} "
                f"({mech['config']['windows']} windows) |",
                f"| next-state latent MSE, RTC -> FBFM | 0.6828 -> 0.6751 | {num(s['next_state_mse_rtc'], 4)} -> "
                f"{num(s['next_state_mse_fbfm'], 4)} (stage-wise) |",
                f"| joint direct correction | nonzero action correction from a state residual | "
                f"the norm of lam J_ZA^T e_Z is {num(j['action_correction_from_state_residual'], 2)} against "
                f"{num(j['state_correction'], 2)} on the states; zero at "
                f"{j['evaluations_with_zero_action_correction']} of {j['evaluations_with_state_feedback']} "
                "evaluations with feedback |"]
    return out + [""]


# Confirmations on fresh episodes: (store A, method A, store B, method B, cell, what B is), stores as campaign/run.
CONFIRMATIONS = [
    ("gains/confirm_push_joint_seed2", "rtc", "gains/confirm_push_joint_seed2_tr316", "fbfm", "push/joint",
     "FBFM, trust region rho 1, kp 316"),
    ("gains/confirm_push_joint_seed2", "none", "gains/confirm_push_joint_seed2_tr316", "fbfm", "push/joint",
     "FBFM, trust region rho 1, kp 316"),
    ("gains/confirm_push_joint_seed2", "rtc", "gains/confirm_push_joint_seed2", "fbfm", "push/joint", "FBFM, kp 1"),
    ("gains/confirm_push_joint_seed2_d4", "rtc", "gains/confirm_push_joint_seed2_d4_tr316", "fbfm", "push/joint",
     "delay 4: FBFM, trust region rho 1, kp 316"),
    ("gains/confirm_push_joint_seed2_d4", "none", "gains/confirm_push_joint_seed2_d4_tr316", "fbfm", "push/joint",
     "delay 4: FBFM, trust region rho 1, kp 316"),
    ("gains/confirm_ball_stop_stagewise_seed2_kp1000", "rtc", "gains/confirm_ball_stop_stagewise_seed2_kp1000", "fbfm",
     "ball_stop/stagewise", "FBFM, kp 1000, no safeguard"),
    ("gains/confirm_ball_stop_stagewise_seed2_kp1000", "none", "gains/confirm_ball_stop_stagewise_seed2_kp1000",
     "fbfm", "ball_stop/stagewise", "FBFM, kp 1000, no safeguard"),
]


def confirmation_rows(root: pathlib.Path, rows) -> list[str]:
    """Paired comparisons across methods and stores that pair (same seed, episodes, disturbances)."""
    from benchmarks.report_records import paired_outcomes
    from fbfm_jax import stats

    out = ["| B | A | cell | episodes | A % | B % | B - A, points | only B / only A | exact McNemar p |",
           "|---|---|---|---|---|---|---|---|---|"]
    for a, ma, b, mb, cell, what in rows:
        if not all((root / st / "config.json").is_file() for st in (a, b)):
            continue
        xa, xb = paired_outcomes(root, a, ma, b, mb, cell)
        ps = stats.paired_summary(xa, xb)
        out.append(f"| {what} ({link(f'results/{b}', b)}) | {METHOD_NAMES.get(ma, ma)} ({link(f'results/{a}', a)}) "
                   f"| {cell} | {xa.size} | {100 * ps.rate_a:.1f} | {100 * ps.rate_b:.1f} | "
                   f"{100 * (ps.rate_b - ps.rate_a):+.1f} | +{ps.b_only}/-{ps.a_only} | {p_value(ps.p_value)} |")
    return out + [""] if len(out) > 2 else []


def safeguard_reading(root: pathlib.Path) -> list[str]:
    """The safeguarded kp grids per cell (benchmarks.sweep_study safeguards) and the confirmations."""
    study = Campaign(root, "gains").runs.get("safeguards_study")
    if not study:
        return []
    out = [f"Per cell and safeguard ({link('results/gains/safeguards_study.json', 'safeguards_study')}, "
           f"`python -m benchmarks.sweep_study safeguards --campaign results/gains --baseline {study['baseline']}`): "
           f"the gains whose success falls more than {100 * study['collapse_points']:.0f} points below the smallest "
           "gain's, the largest 95th-percentile executed action norm over the grid, the best gain, and that gain "
           "against RTC and NONE of the same checkpoint's evaluation (its first episodes, the sweep's; a cell "
           "named with a directory is a model other than the shipped one) and against the best "
           "unguarded gain, each with the exact McNemar p. The best gain is picked on these episodes, so these p "
           "are optimistic; the confirmations below are on episodes it was not picked on.", "",
           "| cell | safeguard | collapses at kp | max p95 norm | best kp | best % | clipped % | vs RTC | vs NONE | "
           "vs best unguarded |", "|---|---|---|---|---|---|---|---|---|---|"]

    def gap(d):
        return f"{100 * d['gap']:+.1f} (p = {p_value(d['p'])})" if d else ""

    for cell, guards in sorted(study["cells"].items()):
        for g in ("none", "trust_region", "clip"):
            e = guards.get(g)
            if e:
                out.append(f"| {cell} | {g} | {', '.join(num(k) for k in e['collapses']) or 'none'} | "
                           f"{num(e['max_p95_action_norm'], 3)} | {num(e['best_kp'])} | "
                           f"{100 * e['best_success']:.1f} | "
                           f"{100 * e['best_clipped_fraction']:.1f} | {gap(e.get('best_vs_rtc'))} | "
                           f"{gap(e.get('best_vs_none'))} | {gap(e.get('best_vs_unguarded_best'))} |")
    out += ["", "![kp grids per safeguard](../results/gains/safeguards_study.png)", "",
            "Confirmation on a fresh seed (seed 2; the grids ran on seed 0, the bisections on seed 1), "
            "1000 paired episodes, delay 8 unless the row says otherwise:", ""]
    return out + confirmation_rows(root, CONFIRMATIONS)


# K = 4 against K = 10 on the fresh episodes of the gains confirmation (seed 2), and within K = 4.
STEPS_CONFIRMATIONS = [
    ("gains/confirm_push_joint_seed2", "rtc", "steps/confirm_push_joint_seed2_k4", "rtc", "push/joint", "K = 4, RTC"),
    ("gains/confirm_push_joint_seed2", "fbfm", "steps/confirm_push_joint_seed2_k4", "fbfm", "push/joint",
     "K = 4, FBFM at kp 1"),
    ("gains/confirm_push_joint_seed2_tr316", "fbfm", "steps/confirm_push_joint_seed2_k4_tr316", "fbfm", "push/joint",
     "K = 4, FBFM, trust region rho 1, kp 316"),
    ("steps/confirm_push_joint_seed2_k4", "rtc", "steps/confirm_push_joint_seed2_k4_tr316", "fbfm", "push/joint",
     "K = 4, FBFM, trust region rho 1, kp 316"),
]


def steps_reading(root: pathlib.Path) -> list[str]:
    """The solver-steps study (benchmarks.sweep_study steps): success against K, each K against K = 10."""
    study = Campaign(root, "steps").runs.get("steps_study")
    if not study:
        return []
    ks = sorted({pt["K"] for s in study["sweeps"].values() for pt in s["points"]})
    out = [f"Success % per K ({link('results/steps/steps_study.json', 'steps_study')}, `python -m "
           "benchmarks.sweep_study steps --campaign results/steps`); a K marked * qualifies: at most "
           f"{100 * study['within']:.0f} point below K = {study['reference_K']} of the same sweep and, if below, not "
           f"significantly (exact McNemar p > {study['alpha']}). "
           + (f"**K = {study['chosen_K']}** is the smallest K that qualifies in all {study['default_solver_sweeps']} "
              f"sweeps of the default solver (Euler, the model at every step; RTC and FBFM on "
              f"{', '.join(study['cells'])})." if study["chosen_K"] else "No K qualifies in every sweep."), "",
           "| sweep | " + " | ".join(f"K = {k}" for k in ks) + " | smallest qualifying K |",
           "|---|" + "---|" * (len(ks) + 1)]
    for run, s in sorted(study["sweeps"].items()):
        pts = {pt["K"]: pt for pt in s["points"]}
        out.append(f"| {run.removeprefix('steps_')} | " + " | ".join(
            f"{100 * pts[k]['success']:.1f}{'*' if pts[k]['qualifies'] else ''}" if k in pts else "" for k in ks)
            + f" | {s['smallest_qualifying_K']} |")
    out += ["", "![success against K](../results/steps/steps_study.png)", "",
            "The study holds at kp 1. At the gain where FBFM helps (the trust region at kp 316, section 'Gains') "
            "fewer steps do not carry over, on 1000 fresh episodes (seed 2; A at K = 10):", ""]
    return out + confirmation_rows(root, STEPS_CONFIRMATIONS)


_FINDINGS = [  # (campaign, heading, narrative before the tables)
    ("headline", "The grid: every method on every shipped model",
     "Every method on every shipped agent checkpoint (`fbfm eval`, one record per cell: the push models are "
     "the flat ones of section 'push and ball_stop: a state flow trained on the kicks...', the stage-wise one's "
     "state flow and the joint one's flow reading the measured slots (the joint one `gpu_jpma`, its reactions to "
     "kicks trained only where a measured slot reveals them), the push_sequence joint one `gpu_jsqm` of the same "
     "section, the ball_stop joint one the flat model trained on the CPU on calm chunks, section 'ball_stop: which "
     "variance...', and the ball_stop stage-wise one the flat model trained on the CPU on the same recipe "
     "(`calm0_stagewise384` there); the push_sequence stage-wise one the flat `gpu_ssqa` of section 'push and "
     "ball_stop: a state flow...'; `cpu_eval_*` ran on the CPU), "
     "delay 8, execution horizon 8, chunks of 24 "
     "actions, 10 Euler steps, DreamZero's lockstep clock, task-default disturbances, kp 1, 1000 paired "
     "episodes per cell. Paired comparisons count the episodes only one of two methods solved, with the exact "
     "McNemar p (`fbfm compare` on two stores, or the columns of one eval). The same campaign holds the p_z "
     "screen and kp bisection of `fbfm sweep` on push and ball_stop (joint), `fbfm predict` and `fbfm mechanism`."),
    ("gains", "Gains on the shipped models: the bisection, the safeguards, a confirmation",
     "The push joint cells here are of the flat model that `gpu_jpm` replaced (kept as "
     "`results/flat_gpu/checkpoints/push_joint.ckpt`). "
     "`bash benchmarks/gpu.sh OUT gains` is the paper's kp log bisection on seed 1 per cell; `safeguards` the kp grid "
     "0.01 to 1000 (two points per decade, 500 paired episodes, seed 0) without a safeguard, with the trust region "
     "(rho 1: the correction at most the native velocity's size, per modality block) and with the endpoint clip at "
     "the largest token norm of the normalised training chunks (`clip_bound`). `rho_*` sweep the trust "
     "region's radius at a fixed gain. On push the bisection, which starts from 0.001, 1 and 100, lands in the "
     "flat region below kp 1 and misses the peak the grid finds between 10 and 100. On ball_stop (stage-wise) "
     "kp 1000 without a safeguard wins with its executed actions in range, but its state error (the table of "
     "`confirm_ball_stop_stagewise_seed2_kp1000`) shows the state flow driven far off its range: the action flow "
     "then reads a broken context, a gain that is not the guided field tracking the observations, and the trust "
     "region, which keeps the state flow in range, gives it up. `*_joint_flat` is the flat ball_stop joint model "
     "shipped since (section 'ball_stop: which variance...'), on the CPU; `*_stagewise_flat` the flat stage-wise "
     "ball_stop model trained on calm chunks on a GPU (`results/recipe_ab_gpu/checkpoints/`, section 'ball_stop: "
     "the recipe A/B on a GPU'), on the CPU: its native actions already have a 95th-percentile norm of 1.8."),
    ("pid", "P, PI and PID feedback at the bisected gains",
     "`bash benchmarks/gpu.sh OUT followup`: at each cell's bisected kp, ki swept over 0 to 1 (ki = 0 is the "
     "proportional law), then kd at the best ki, 1000 paired episodes (fbfm_jax/pid.py derives the terms). "
     "vs_best_p in each row is the exact McNemar p against the sweep's best point. `*_flat_tr31.6` are the flat "
     "ball_stop models of section 'Gains' (`*_joint_flat`, `*_stagewise_flat`) at their best guarded gain, the "
     "trust region at kp 31.6, on the CPU (a tie for the best ki goes to the value nearest 1, as in the sweeps)."),
    ("steps", "Fewer model evaluations per chunk",
     "`bash benchmarks/gpu.sh OUT followup`: `fbfm sweep --param num_steps` over K = 2 to 10 for RTC and FBFM, with "
     "Euler and AB2, and FBFM with the Jacobian reused every second step (`--native-every 2`), 500 paired "
     "episodes per point, delay 8, kp 1; on ball_stop only the Euler sweeps of the joint model finished within "
     "the device time (`*_cpu`: the stage-wise model at K = 4 and 10 only, on the CPU). The default stays K = 10: "
     "with those two sweeps no smaller K qualifies in every sweep, and K = 4, which qualifies in the other six, "
     "loses FBFM's gain at the trust-region gain (the last table)."),
    ("recipe_ab", "ball_stop: which variance in the training chunks costs the open-loop success",
     "The flat ball_stop models of `flat_gpu` solve most disturbed episodes when they replan after every action "
     "but under half when they execute 8 actions of each chunk, while the kick-blind chunked planner of "
     "`results/sim/experts.md` solves all of them at delay 8: their chunks are wrong open loop. A model conditioned "
     "on the history cannot foresee a kick inside its chunk, so kicked forks (the episode's own, or `fbfm data "
     "--fork-kick-prob`) and stale prefixes are variance it learns to sample, and in a synchronous chunk it acts on "
     "kicks that never come. Flat joint models trained from scratch on one CPU core each (width 384, batch 256, "
     "2000 episodes of demonstrations, `recipe_ab.json` has the data commands): `calm0` on forks without any kick "
     "(`--fork-disturb off --stale-fraction 0`), a chunk a deterministic function of its start; `calmk` with a "
     "quarter of the forks kicked in their first 8 steps and 30% stale prefixes; `listen_*` on `calm0`'s chunks "
     "plus 2000 episodes with half the forks kicked as action-only windows (`fbfm train --action-only-data`: "
     "their state loss is masked), so that the actions learn to follow in-chunk states the state flow does not "
     "learn to imagine. Disturbed, delay 8, kp 1, 1000 paired episodes. `flat_k*` and `flatgpu_bs_*` are the "
     "`flat_gpu` joint model at other solver steps, undisturbed, and replanning after every action; `shipped_bs_off` "
     "the step-layout joint model undisturbed. The `calm0` joint model is now the shipped "
     "`checkpoints/ball_stop_joint.ckpt`; the step-layout one it replaced is in `results/grid/checkpoints/`. "
     "`calm0_stagewise` is the stage-wise model on `calm0`'s chunks (width 256, one core, 48 minutes): its delayed "
     "methods beat the step-layout stage-wise model then shipped, its synchronous chunk does not (63.7% against "
     "80.4%; at temperature 0, section 'Low-temperature sampling', it comes close). `calm0_stagewise384` is the "
     "same recipe at width 384 (5.2M parameters) on 3000 episodes, one background job on both cores of the 2-core "
     "machine: the demonstrations in 152 s, then 81k steps in 3705 s (65 minutes in all; validation loss 0.066, "
     "the GPU-trained `recipe_ab_gpu/ab_calm0` at width 256: 0.074). It keeps 77.8% synchronous (undisturbed, "
     "200 episodes: 92.0%, `competence/ball_stop_stagewise_flat`; the step-layout model: 84.0%) and every delayed "
     "method gains about 10 points over the step-layout model (NONE 32.9%, RTC 31.6%, BID 32.6% against 21.9%, "
     "21.8%, 24.9%), FBFM less (26.3% against 20.6%), so FBFM trails RTC by 5.3 points (exact McNemar p 1.3e-8; "
     "the step-layout model: 1.2, p 0.073), clipping 1.9% of action coordinates against RTC's 1.0%. It is now the "
     "shipped `checkpoints/ball_stop_stagewise.ckpt` (headline cell `headline/cpu_eval_ball_stop_stagewise`): "
     "the step-layout model, trained in four stages on GPUs on the older trajectory windows, has no CPU recipe "
     "(its 38.7M training windows would take 11.8 h here, `training_cost/cpu_ball_stop_stagewise_step`) and "
     "stays in `results/step_gpu/` as the A/B baseline. At temperature 0 (`temperature/"
     "ball_stop_stagewise_flat_t0`) the new model's synchronous chunk solves 89.3%, and FBFM 26.4% against RTC's "
     "33.0% and NONE's 35.4%. Its kicked screen (`coupling/ball_stop_stagewise_calm0_384_kicked`) puts FBFM's "
     "oracle distance at 0.98 of RTC's (0.97 with every observation at once), while the native action flow on a "
     "context right in every slot is at 0.155 against RTC's 0.544: the action flow acts on a right context, and "
     "what FBFM's state flow does not do is carry the measured slots into the later ones."),
    ("observed", "ball_stop: observed windows, a model told what the sampler will observe",
     "The calm recipe (`calm0` of the section before) buys open-loop competence and no coupling: nothing in a calm "
     "chunk depends on its states beyond the history. Observed windows (`fbfm data --observe-fraction 0.5`, "
     "`observed.json` has the data command) are what a chunk generated under delay d with state feedback sees: a "
     "committed prefix of o <= 8 actions from the earlier plan and, in half of them, a kick that an observed slot "
     "reveals, the expert reacting from step o on; the other half of the forks stay calm. A model trained with "
     "`--observe-max 8` reads o beside its goal, and the rollout tells it o = d under FBFM and o = 0 otherwise, so "
     "NONE, RTC and the synchronous chunk keep the calm prior. `rtc_told` (RTC told o = d) and `fbfm_untold` (FBFM "
     "told o = 0) split what the conditioning and the feedback each do. `obs_*` are flat models trained from "
     "scratch on one CPU core each (joint width 384, stage-wise 256, batch 256, about 50 minutes); `obsft_joint` "
     "is the shipped `calm0` joint model fine-tuned on the same data (`fbfm train --init`, its task input widened "
     "by a zero row, so it starts as the calm model for every o). Disturbed, delay 8, kp 1, 1000 paired "
     "episodes; `kp_trust_region_obs_joint` is FBFM's gain on `obs_joint` under the trust region. Their "
     "coupling screens are in section 'Coupling' (`ball_stop_*_obs*_kicked`). The reading: in none of the three "
     "does FBFM beat RTC, and `rtc_told` lands where FBFM does, so telling the model o = d costs what it costs "
     "and the state feedback does not win it back, at any gain of the trust-region grids; the synchronous success "
     "falls below `calm0`'s in all three. The fresh actions read their states more (the Jacobian screens) without "
     "moving towards the delay-free replan (the oracle distances). The shipped model stays `calm0`."),
    ("recipe_ab_gpu", "ball_stop: the recipe A/B on a GPU",
     "Four flat ball_stop models trained from scratch as concurrent processes on one H200 in one device call "
     "(`benchmarks/gpu_recipe_ab.sh`, 3000 episodes of demonstrations per set, batch 512, about 6 minutes each; "
     "`recipe_ab_gpu.json` has the data commands): `calm0` (stage-wise; forks without kicks or stale prefixes, the "
     "recipe of the shipped joint model), `calm` (joint and stage-wise; 30% of the forks with a stale committed "
     "prefix and the expert's correction after it, no kicks) and `obsk2` (joint; the observed windows of section "
     "'observed windows' with a kick in a fifth of them, told o). Each is evaluated at temperature 1 (`ab_*`, the "
     "script's evaluation) and 0 (`*_t0`, section 'Low-temperature sampling'), 1000 paired disturbed episodes, "
     "delay 8, kp 1. `calm0_stagewise` in section 'ball_stop: which variance...' is the same recipe trained on one "
     "CPU core for 48 minutes on 2000 episodes. None of these models lets FBFM beat RTC; stale prefixes cost the "
     "synchronous chunk without moving the delayed methods. The `calm0` stage-wise checkpoint is kept in "
     "`results/recipe_ab_gpu/checkpoints/` for the safeguard grids of section 'Gains'."),
    ("temperature", "Low-temperature sampling: the initial noise's scale",
     "`--temperature T` scales every chunk's initial noise (T = 1 samples the model's distribution; T = 0 runs the "
     "flow from the noise's mean, so a chunk is a deterministic function of its condition); it is a traced value, "
     "so `fbfm sweep --param temperature` is one compile. `temp_*` sweep it for sync, NONE, RTC and FBFM on the "
     "shipped ball_stop joint model (1000 paired disturbed episodes, delay 8, kp 1); `ball_stop_joint_t0*` are "
     "its grid, its delay curve and the 16-action open-loop control of section 'ball_stop: success against the "
     "delay' at T = 0 (BID's candidates are then one chunk, so BID is NONE); "
     "`calm0_stagewise_t0` the CPU-trained calm stage-wise model and `ball_stop_stagewise_t0` the step-layout one "
     "then shipped (`ball_stop_stagewise_flat_t0`: the flat one shipped since, section 'ball_stop: which "
     "variance...') at "
     "T = 0; `push_t0` and `kp_trust_region_push_*_t0` the push models shipped then. The reading on ball_stop: the "
     "synchronous chunk's failures at T = 1 are mostly sampled variance (success up and the clipped fraction "
     "below 1% as T falls: 84.9% to 94.2% joint, 80.4% to 96.0% for the step-layout stage-wise model), and every "
     "delayed method gains with it, all alike (5 to 6 points joint, 16 stage-wise): the noise is not "
     "what keeps FBFM from beating RTC there, at any trust-region gain. Against the delay (the curve beside its "
     "T = 1 twin in section 'ball_stop: success against the delay'), RTC's committed prefix is worth 20 points "
     "over NONE at d = 2 and 11 at d = 4, nothing at d = 8. On push T = 0 is no free gain: NONE rises (joint "
     "33.0% to 40.4%), RTC falls (33.7% to 30.2%), and FBFM's trust-region gain no longer helps (the best of its "
     "grid is 37.2% against 46.6% at T = 1): FBFM's advantage at large gains there comes with sampling at T = 1 "
     "(why is not measured here). On the step-layout stage-wise ball_stop model without a safeguard "
     "(`kp_none_ball_stop_stagewise_t0`) kp 316 and 1000 solve more, with the state flow driven off its range "
     "(state error 2e7 and 2e9) and the executed actions shrunk: the broken-context regime of section 'Gains', "
     "not the guided field tracking the observations; the trust region keeps it out, and gains nothing. On "
     "push_sequence T = 0 costs the synchronous chunk most of its success (section 'push_sequence: the calm "
     "recipe'). The default stays T = 1, the model's own distribution."),
    ("delays", "Success against the delay: ball_stop, the push models, and the open-loop horizon",
     "The shipped ball_stop joint model at delays 1, 2 and 4 (execution s = d; `ball_stop_joint_d*`, with d = 8 "
     "from the headline grid's CPU record) and two synchronous controls: chunks executed 4 actions at a time "
     "without delay (`ball_stop_joint_sync_s4`), and at d = 8 an execution horizon of 16 (`ball_stop_joint_d8_s16`: "
     "sync runs 16 actions of each chunk open loop, the delayed methods the chunk's actions 8 to 23). 1000 paired "
     "disturbed episodes, kp 1, temperature 1. The reading: replanning every 1 or 4 steps solves almost every "
     "episode, 16 actions open loop about half: what the delayed methods lose at d = 8 is the model's open-loop "
     "accuracy deep into its chunk (their fresh actions are its actions 8 to 15) and a committed prefix that the "
     "new chunk's own plan disagrees with (the prefix error), which neither RTC's nor FBFM's guidance repairs "
     "here (at d = 8 the first matters: the beta sweep below halves the prefix error and moves no episode). "
     "RTC beats NONE at d = 2 by 21.5 points and at d = 4 by 2.3, and is level with it at d = 8: the prefix "
     "it commits is the previous chunk's far half, the least accurate part of it, and the longer the delay the "
     "more of it there is.\n\n"
     "The push models whose flows read the measured slots, at d = 1, 2 and 4 (`push_d*`, the joint `gpu_jpm` and "
     "the shipped stage-wise model in one record; d = 8 from their headline cells), and the stage-wise one with "
     "the clock over its state flow alone "
     "(`push_stagewise_d*_state_clock`; d = 8 from `revealed/cpu_po_state_clock`, the same checkpoint): "
     "[success_vs_delay_push.png](../results/delays/success_vs_delay_push.png) and "
     "[its state-clock twin](../results/delays/success_vs_delay_push_stagewise_state_clock.png). At d = 1 and 2 "
     "every method solves 99.9% to 100%. At d = 4 RTC leads NONE on the stage-wise model (89.8% against 85.5%) and "
     "trails it on the joint one (75.4% against 84.7%, FBFM 79.3%), whose fresh actions follow the committed "
     "prefix closely under RTC and FBFM (prefix error 0.088 and 0.067 against NONE's 0.304) into episodes that "
     "run longer (92.4 and 90.2 steps against 87.2); with the state clock FBFM solves 97.9% there (p 2.5e-15 "
     "against RTC). At d = 8 FBFM leads both on both models; RTC leads NONE on the joint model (20.3% against"
     " 19.1%) and trails it on the stage-wise one (23.8% against 25.5%). On the joint model shipped since "
     "(`gpu_jpma`, `push_joint_d*`, [success_vs_delay_push_joint.png](../results/delays/"
     "success_vs_delay_push_joint.png)) every method solves 100.0% at d = 1 and 2, RTC leads NONE at d = 4 (91.4% "
     "against 89.1%, exact McNemar p 0.033; FBFM 94.4%), and at d = 8 RTC is 0.4 points under NONE (25.8% against "
     "26.2%, 34 episodes only RTC solved against 38, p 0.72; `fbfm compare` on the headline store) while FBFM "
     "solves 49.8%.\n\n"
     "How hard the prefix is held does not matter on ball_stop at d = 8. `ball_stop_joint_beta_rtc` and "
     "`_fbfm` sweep the guidance cap beta of App. B (one compile each, 500 paired disturbed episodes, kp 1) on "
     "the shipped joint model: RTC solves 32.0% to 33.8% and FBFM 32.4% to 33.4% over beta 1 to 100 (NONE: "
     "32.6%), and from beta 1000 the guided field diverges (clipped fraction 59%). `ball_stop_joint_beta1` and "
     "`_beta100` are the two ends on the same episodes: beta 100 halves RTC's prefix error (0.477 to 0.236; NONE "
     "0.546) and FBFM's (0.466 to 0.203) and RTC's state error (0.076 to 0.038), and success stays at 32.8% and "
     "32.0% (FBFM 32.6%, 32.4%). The prefix error does not fall under 0.2 at any stable cap, but halving it "
     "moves no episode: what the delayed methods lose on ball_stop is the accuracy of the fresh actions 8 to 15 "
     "themselves (the 16-action open-loop control above), not their disagreement with the committed prefix."),
    ("push_sequence_calm", "push_sequence: the calm recipe",
     "A flat joint push_sequence model trained from scratch on one CPU core (42 minutes, batch 256) on calm "
     "self-consistent chunks (forks without kicks or stale prefixes, the recipe of the shipped ball_stop joint "
     "model; `push_sequence_calm.json` has the data command), against the shipped step-layout model's 88.4% "
     "synchronous and 4.1% / 3.2% / 3.5% for NONE / RTC / FBFM (section 'The grid'). 1000 paired disturbed "
     "episodes, delay 8, kp 1, at temperature 1 and 0. It is below the shipped model in every method, so the "
     "shipped one stays; at temperature 0 its synchronous success falls from 83% to 36% (its episodes then run "
     "305 steps on average against 164; why, not examined), the one task here where T = 0 costs the synchronous "
     "chunk."),
    ("later_noise", "ball_stop: the stage-wise action flow taught to weigh measured states",
     "The coupling screens of the stage-wise models put FBFM's shortfall between the states and the actions: given "
     "the realised observed slots and the delay-free replan's later slots as its context, the action flow lands "
     "near the replan (exact context); given the realised slots and its own state flow's later ones, no nearer than "
     "NONE (inpaint). In training both kinds of slot are the clean truth, and the later ones, which already hold the "
     "expert's reaction, predict the actions best. `fbfm train --later-noise S` noises only the context slots past "
     "the window's o (u S N(0, 1), u ~ U(0, 1) per window: the conditioning augmentation of cascaded generators), "
     "so that the action flow learns what a measured slot reveals. Flat stage-wise models from scratch on one CPU "
     "core each (48 and 43 minutes, batch 256; `later_noise.json` has the data): `obs_ln1` and `obs_ln3` are "
     "`observed/obs_stagewise` (S = 0) with S = 1 and 3; `split_ln0` and `split_ln3` train the state flow on "
     "observed windows without kicks only and the action flow also on windows that all reveal a kick "
     "(`--action-only-data`), so that the state flow, told o, has nothing to imagine. Their screens are "
     "`ball_stop_stagewise_obs*` and `ball_stop_stagewise_split*` in section 'Coupling', with a kick in every "
     "delay (`_kicked`) and without. The reading: the augmentation does what it is for on kicked launches, in both "
     "data sets: FBFM's oracle distance falls from 1.05 and 1.02 times RTC's at S = 0 to 0.81 and 0.80 at S = 3 "
     "(the issue's bar is 0.7), with inpainting at the same place, because the state flow still does not carry "
     "what the measured slots reveal. On calm launches, most of the closed loop, the told model under FBFM stays "
     "farther from the replan than RTC: 2.65, 2.20 and 1.70 times RTC's at S = 0, 1, 3 on the observed-window "
     "data, 1.47 and 1.33 with the state flow kept calm. The closed loop follows the calm launches: FBFM trails RTC "
     "in every model (-4.5, -2.3 and -5.7 points; split -5.7 and -5.7; at temperature 0 split_ln3 is level, -0.7), "
     "and the observed windows' stale prefixes cost these models the synchronous chunk (25% to 42% at T = 1, "
     "against 80% for the stage-wise model then shipped), so none is shipped."),
    ("measured", "ball_stop: a state flow that reads the measured slots, and the cost of the context refresh",
     "The later-noise models left FBFM's shortfall in the state flow: it does not carry what the measured slots "
     "reveal into the later ones, guided or inpainted. `fbfm train --state-measured` gives the flat stage-wise state "
     "flow the measured slots as an input (W Y and W per slot, the feedback's target and slot weights; zero under "
     "NONE and RTC, which have no state feedback), trained on the slots each observed window reveals, released one "
     "by one at random as the clock releases them: it learns p(Z | H, measured slots) instead of being pulled "
     "towards them. `sm_told` and `sm_untold` are `observed/obs_stagewise` (the arm without the input) with it, told "
     "o and not (one CPU core each, 45 minutes, about 75k steps against obs_stagewise's 121k; `measured.json` has "
     "the data). Their screens are `ball_stop_stagewise_sm_*` in section 'Coupling' (`_state_clock`: "
     "`--clock-stages state`, the clock spread over the state flow alone). `fbfm_own_context` is an ablation: FBFM's "
     "state flow, and the action flow on its endpoint as generated, without the refresh of eq. "
     "state-context-refresh; it is also run on `recipe_ab/calm0_stagewise` and on the step-layout stage-wise model "
     "then shipped, "
     "beside FBFM at kp 0.001 (the refresh with next to no state guidance). Disturbed, delay 8, 1000 paired "
     "episodes. The reading: the input works where the observations reach the state flow in time: with every "
     "transition released before the first evaluation, FBFM's oracle distance is 0.51 and 0.62 times RTC's on "
     "kicked launches (obs_stagewise: 0.93) and 0.92 and 0.72 on calm ones (obs_stagewise: 2.1), the first "
     "ball_stop ratios under the issue's 0.7. But no clock a robot can run gets there: under the default lockstep "
     "clock the state flow sees slot 0 only from tau 0.8 and slot 1 never (1.06 and 0.98 kicked; 3.0 and 1.0 calm), "
     "and spreading the clock over the state flow alone reaches 0.78 kicked for sm_told. In the closed loop FBFM "
     "trails RTC in both (-4.1 and -6.3 points), and at kp 0.001 as well. The ablation says why every flat ball_stop "
     "stage-wise model has lost 4 to 6 points to RTC: the refresh. On calm0, FBFM at kp 0.001 loses 5.8 points with "
     "a state error at RTC's, and FBFM without the refresh ties RTC (27.8 and, with the state clock, 29.0 against "
     "28.8), while with it FBFM's actions are larger and clipped more often (max norm 2.22 against 1.73). A context "
     "that splices measured slots into slots predicted without them is one the action flow never saw in training, "
     "so it answers with actions no chunk of the data holds (on the step-layout model shipped then, whose actions stay "
     "small, it costs 1.1 points: 20.6 against 21.7 without it). On the push stage-wise model shipped then the refresh "
     "is all of FBFM's gain: +2.8 points over RTC (p 0.005) with 5.5% of the action coordinates clipped against "
     "2.2%, and +0.2 without it. Neither measured model is shipped: the observed windows cost them the synchronous "
     "chunk (26% and 21%), and trained for fewer steps than obs_stagewise they trail it in every method (the paired "
     "rows under 'Paired checks across stores'). `calm0_splice` and `listen_splice` train the action flow on such "
     "contexts (`fbfm train --context-splice 8`: half the windows keep the clean states up to a random offset "
     "r <= 8 and take the state flow's own prediction from noise after it), on calm0's data and on it plus "
     "kicked forks as action-only windows (37 minutes, about 70k steps each). The splice removes most of the "
     "refresh's cost (calm0_splice: FBFM 25.2 against RTC 25.9, p 0.30, and 26.0 without the refresh; "
     "listen_splice: -3.2 and -1.3), but it costs the model itself: the synchronous chunk falls from calm0's 63.7% "
     "to 41.2% and 32.3%, and RTC from 28.8% to 25.9% and 19.3%. Neither is shipped."),
    ("splice", "ball_stop and push: the action flow trained on spliced contexts, against controls of the same budget",
     "The splice of section 'measured' removed most of the refresh's cost but trained for 70k of calm0's 125k steps "
     "and lost 22 points of synchronous success. Here every arm trains from scratch on one GPU with the same budget "
     "(`benchmarks/gpu_splice.sh`: six concurrent processes per call, batch 256, 100k steps or as many as the call's "
     "time allowed, 85k to 100k, as each `*_train.json` says; `splice.json` has the data), against its own control "
     "at splice fraction 0 (`fbfm train --context-splice 8 --splice-fraction F`, F = 1/4 and 1/2): ball_stop calm0 "
     "(`c0*`), ball_stop observed windows with the measured input of section 'measured' (`sm*`), ball_stop listen, "
     "kicked forks as action-only windows (`L*`), and push on the shipped push models' recipe (`p*`). Evaluated on "
     "the CPU, 1000 paired disturbed episodes, delay 8, kp 1; the screens are `*_gs_*_kicked` in section 'Coupling', "
     "and [splice_gap.png](../results/splice/splice_gap.png) plots FBFM's paired gap to RTC and the synchronous "
     "success against F. The reading: on calm0 the splice removes the refresh's cost and keeps the model: FBFM "
     "against RTC goes from -4.9 points (p 8e-8) to -0.6 (p 0.48) and -1.5 (p 0.053), the synchronous chunk stays "
     "(59.1%, 57.0%, 65.2%), and FBFM's largest action norm is unchanged (2.25), while RTC's and NONE's success is "
     "unchanged or higher: the synchronous chunk lost in section 'measured' was the short schedule. A replicate on "
     "the CPU (`cpu_calm0_f25`: a quarter spliced, calm0's own data and one core, 123k steps against its 125k) "
     "agrees: synchronous 61.5% against 63.7%, FBFM against RTC -1.2 points against -4.6. The splice shrinks the "
     "refresh's cost on listen (-6.1, -3.7, -2.4) but not on sm (-5.7, -2.9, -6.0); both recipes cost the "
     "synchronous chunk 18 to 33 points against calm0 at the same fraction. But nowhere does FBFM beat RTC on "
     "ball_stop: tied at best, FBFM's fresh actions are no nearer the delay-free replan than RTC's (0.98 to 0.99 of "
     "RTC's oracle distance on kicked launches for c0*, 0.94 for the spliced listen models), also with the clock "
     "spread over the state flow alone (`*_state_clock`: every measured slot is in the action context; c0_f50 FBFM "
     "29.3 against RTC 31.7, oracle 0.98). The ceiling says where the information stops: with the true states in "
     "every slot of its context the same action flow comes to 0.15 to 0.22 of the oracle distance (RTC: 0.53), so "
     "the action flow reads its context; what it gets under FBFM is two measured slots beside later slots that a "
     "calm state flow predicts without the kick they reveal. The state flow that reads the measured slots (sm*) "
     "carries them (0.49 to 0.53 of RTC with every observation at once) but is the weaker model; with the state "
     "clock sm_f25 comes to 0.77 of RTC's oracle distance on kicked launches, the nearest of any clock a robot can "
     "run, and still trails RTC in the closed loop (22.5% against 25.8%, p 0.009, 4.8% of the action coordinates "
     "clipped). On push the splice makes the action flow read the measured slots (oracle distance 0.98, 0.89, 0.83 "
     "of RTC under lockstep; 0.91, 0.70, 0.60 at once), while FBFM's closed-loop gain over RTC stays within its "
     "interval (+2.3 p 0.011, +0.9 p 0.40, +1.8 p 0.092; clipped 5.0%, 4.0%, 3.8% against RTC's 2.4% to 3.3%) and "
     "without the refresh it is none (-0.3, -0.2, -1.2). None of these is shipped: none meets the issue's bars, and "
     "the step-layout ball_stop model shipped then kept a better synchronous chunk."),
    ("revealed", "push and ball_stop: a state flow trained on the kicks its measured slots reveal",
     "Section 'splice' left FBFM's shortfall in the state flow: a calm one does not carry a measured kick into the"
     " later slots, and the one that reads the measured slots (`--state-measured`, trained on observed windows) "
     "lost the synchronous chunk. Two switches go after the suspects: `fbfm data --observe-prefix calm` commits in"
     " each observed window the expert's plan from the fork's start made without the kick (instead of the previous"
     " fork's plan plus noise), and `fbfm train --revealed-only` counts a window's state loss only where no kick "
     "fires in its chunk or a slot shown as measured reveals it (`sim.data` now records each fork's kick step), so"
     " the state flow learns p(Z | H, measured slots) without imagining kicks that nothing measured shows. Flat "
     "stage-wise models from scratch, one CPU core each for 50 minutes (`revealed.json` has the data commands; "
     "each `*_train.json` its steps): `cpu_ocr` is ball_stop's `sm_f25` of section 'splice' with both switches; "
     "`cpu_po` is push's `p_f50` plus 0.3 of the plain set's forks such observed windows, told o, with the "
     "measured input and both switches; `cpu_pop` and `cpu_pot` are `cpu_po` without `--revealed-only` and without"
     " `--state-measured`. 1000 paired disturbed episodes, delay 8, kp 1, under the lockstep clock and with the "
     "clock over the state flow alone (`*_state_clock`, LingBot-VA's: the action flow runs once every transition "
     "of the delay is in); `*_seed2` on fresh episodes; the screens are `*_rv_*` in section 'Coupling' and "
     "[revealed_gap.png](../results/revealed/revealed_gap.png) plots the gaps and the oracle ratios beside the "
     "controls. The reading: on push the recipe makes FBFM win, by a margin no earlier model here came near. "
     "`cpu_po` keeps the synchronous chunk (100.0%) and under the lockstep clock FBFM solves 36.7% against RTC's "
     "23.8% and NONE's 25.5% (+12.9 and +11.2 points, exact McNemar p 5e-17 and 1e-11; the control `p_f50`: +1.8, "
     "p 0.092), and 37.0% against 25.4% and 28.6% on fresh episodes (p 9e-15 and 1.5e-7). With the state clock "
     "FBFM solves 86.3% (fresh: 84.1%) against the same RTC and NONE (p < 1e-140); the control gains there too "
     "(30.9% against RTC's 18.8%), so the clock is worth 12 points and the recipe 50 more. Without the refresh "
     "(`fbfm_own_context`) FBFM still solves 70.7%: the state flow itself carries what the measured slots show "
     "into the later ones. The screen agrees: FBFM's oracle distance on kicked launches is 0.77 of RTC's under "
     "lockstep and 0.44 with the state clock (control 0.83 and 0.63), and the fresh actions' Jacobian on the "
     "observed slots at tau 0.5 is 0.80 (control 0.53). FBFM's clipped fraction is 3.1% (state clock 2.7%) against"
     " RTC's 2.4% and the synchronous chunk's 2.6%: the push expert's own actions leave the range that often, so "
     "no method on this task's models comes under the issue's 1%. Both switches count: trained for 64k steps (the "
     "cores were shared; `cpu_po` had 100k), `cpu_pop` (state loss on every kick) and `cpu_pot` (no measured "
     "input) lead RTC by 11.0 and 8.6 points under lockstep and come to 52.8% and 52.9% with the state clock (RTC "
     "15.6% and 16.7%), and without the measured input the refresh is all of the gain (`fbfm_own_context` 19.6%). "
     "On ball_stop the same switches recover half of the synchronous chunk that the observed windows cost (47.7% "
     "against `sm_f25`'s 32.7%; calm `c0_f25` 57.0%) and bring the screen under the issue's 0.7 for the first time"
     " with a clock a robot can run (0.68 with the state clock, 0.79 lockstep), yet FBFM trails RTC in the closed "
     "loop (20.4% against 27.2% lockstep, 20.8% with the state clock; clipped 4.4% and 5.2% against RTC's 1.6%): "
     "nearer the delay-free replan on kicked launches, its larger actions cost ball_stop's episodes more than they"
     " gain. `cpu_po` is shipped as `checkpoints/push_stagewise.ckpt` (its headline cell is "
     "`headline/cpu_eval_push_stagewise`; the flat GPU model it replaces is in `results/flat_gpu/checkpoints/`).\n\n"
     "Where ball_stop's loss sits, and how far the recipe carries. Split by the episode's kick step "
     "(`cpu_ocr_by_kick`), FBFM's loss is in the episodes without a kick (29.8% against RTC's 40.1% and NONE's "
     "41.1% over 496 of them) as much as in the kicked ones: its guidance costs episodes where there is nothing to "
     "correct. It is not the gain: over kp 0.03 to 3 FBFM solves 19.2% to 19.6% (`cpu_ocr_kp`, clipped 4.3% to "
     "4.4% throughout), so what the feedback writes into the context, not how hard it pulls, is what the action "
     "flow pays for. Telling the model which slots are measured works against it on ball_stop (`cpu_ocr_told`: "
     "FBFM 20.4%, untold 25.0%) and for it on push (`cpu_po_told`: 36.7% against 27.4%). At temperature 0 (the "
     "flow from the noise's mean, `*_t0`) ball_stop's synchronous chunk climbs from 47.7% to 73.9% (`cpu_bok`: "
     "29.6% to 75.1%): most of what the synchronous bar misses there is the sampled noise, yet FBFM still trails "
     "RTC (22.2% against 31.9%; `cpu_bok_t0` 26.3% against 33.9%). Trained as push's sets on ball_stop "
     "(`cpu_bok` on the CPU; `gpu_bps`, `gpu_bpo` with half the contexts spliced, and the joint `gpu_jbo`, each "
     "100k steps on an H100), ball_stop keeps neither the synchronous chunk (29.1%, 28.6%, 18.1%; at temperature "
     "0 68.0%, 42.0%) nor a gain for FBFM (17.3% against RTC's 22.8%, 16.2% against 18.4%, 14.3% against "
     "14.5%; with the state clock 19.7% and 15.4%): the budget is not what ball_stop lacks. On push_sequence "
     "`cpu_po`'s recipe (`cpu_sqo`) gives the largest state-clock gain of any second task here (FBFM 28.6% "
     "against RTC's 0.3%, NONE 0.5%; lockstep 5.4%) but loses synchronous success (68.9% against the shipped "
     "model's 83.4%). The joint model on `cpu_po`'s push sets (`gpu_jpo`, H100-trained) keeps the synchronous "
     "chunk (100.0%) and FBFM leads RTC by 3.4 points (21.6% against 18.2%, p 0.0048) but not NONE (19.6%, p "
     "0.12), all below the flat joint model then shipped (NONE 33.0%, RTC 33.7%, FBFM 34.0%). None of these is "
     "shipped.\n\n"
     "The joint flow reading the measured slots. `fbfm train --state-measured` on a joint model gives the one "
     "flow over [Z; A] the measured slots as an input (W Y and W per slot, zero under NONE and RTC), so its actions"
     " read them directly instead of through the endpoint Jacobian; `gpu_jpm` is `gpu_jpo` with it (the same sets "
     "and flags, 100k steps on an H100). FBFM solves 35.3% against RTC's 20.3% and NONE's 19.1% (+15.0 and +16.2 "
     "points, exact McNemar p 1.6e-20 and 2.3e-22; synchronous 99.8%), and 35.0% against 17.6% and 18.0% on fresh "
     "episodes (`gpu_jpm_seed2`, p 3e-25 and 1.3e-24): against `gpu_jpo`, the input turns a 3.4-point lead into "
     "15. The screen moves with it: FBFM's oracle distance on kicked launches is 0.78 of RTC's (0.41 with every "
     "observation at once; `gpu_jpo` was not screened, the flat joint model it replaces 0.99) and the fresh actions"
     "' Jacobian on the observed slots at tau 0.5 is 0.23 (that model: 0.11). FBFM clips 3.0% of action "
     "coordinates (fresh: 3.1%) against the synchronous chunk's 2.6%, over the issue's 1% for the reason given "
     "for push above. On ball_stop the input does not rescue the recipe: `gpu_jbm` (on `gpu_jbo`'s sets) keeps "
     "17.6% synchronous and FBFM trails RTC (11.4% against 14.0%), and without the kicked forks (`gpu_jbmo`, the "
     "observed-window set alone) 20.0% and 16.6% against 15.7% (p 0.41); their screens are 0.88 and 0.84. "
     "Its gain (`gpu_jpm_kp`, 500 episodes of seed 1): FBFM climbs from 31.8% at kp 0.1 to 36.6% at 1 and 58.2% "
     "at 30, but from kp 10 its actions grow (largest norm 2.95, then 6.0; clipped 4.5%, then 9.8%) and its state "
     "error with them, App. E's saturation; with the trust region (`gpu_jpm_kp_tr`) the largest norm stays at 1.7 "
     "to 1.9 and success peaks at kp 316 (46.6%), which on 1000 fresh episodes (`gpu_jpm_seed2_tr316`) solves "
     "46.6% against RTC's 17.4% and NONE's 18.0% (p 3e-54 and 1.1e-49; clipped 3.1%). The stage-wise push model "
     "gains nothing from it (`cpu_po_kp_tr`: 37.8% to 41.0% over kp 1 to 316, best at 1): its state flow's own "
     "reading of the measured slots already carries what the guidance would add. "
     "The recipe trains on the CPU: `cpu_jpm`, the same on one core for 48 minutes (143k steps, its sets "
     "generated again there), solves 35.1% with FBFM against RTC's 17.3% and NONE's 19.9% (p 7e-28 and 1.9e-19; "
     "synchronous 99.7%). `gpu_jpm` was shipped as `checkpoints/push_joint.ckpt` until `gpu_jpma` below replaced "
     "it (it is now `results/revealed/checkpoints/push_joint.ckpt`, its headline cell "
     "`revealed/cpu_eval_push_joint`; the flat GPU model it replaced and its record are in `results/flat_gpu/`).\n\n"
     "Reactions trained where a measured slot reveals the kick. `fbfm train --revealed-actions` carries "
     "`--revealed-only`'s rule to a joint flow's actions: an action at a chunk index past a kick's step reacts to "
     "the kick, so it trains only where a slot shown as measured reveals it; the actions before the kick always "
     "train. Without it the flow's p(A | H, measured slots) holds, at some draws, reactions to kicks that nothing "
     "measured shows. `gpu_jpma` is `gpu_jpm` with it (the same sets, generated again in the call, and flags; 100k "
     "steps on an H200 as one of four concurrent processes). FBFM solves 49.8% against RTC's 25.8% and NONE's "
     "26.2% (+24.0 and +23.6 points, exact McNemar p 1.5e-42 and 1.8e-40; synchronous 100.0%), and 47.6% against "
     "26.1% and 26.8% on fresh episodes (`gpu_jpma_seed2`, p 2.4e-37 and 7.2e-32), clipping 1.7% of action "
     "coordinates, fewer than the synchronous chunk (2.1%) and RTC (2.7%); a lower temperature does not bring it "
     "under the issue's 1% either (`gpu_jpma_t05`: 1.3% at T 0.5, the synchronous chunk 1.4%, FBFM 50.0% against "
     "RTC's 36.2% and NONE's 38.1%, p 3e-16 and 1.7e-11; `gpu_jpma_t0`: 1.3%, synchronous 1.9%). Its kicked screen "
     "puts FBFM's oracle "
     "distance at 0.70 of RTC's (0.35 with every observation at once); the fresh actions' Jacobian on the observed "
     "slots at tau 0.5 falls to 0.05 (`gpu_jpm`: 0.23) while the block of the fresh actions on the measured input "
     "(`fbfm coupling`'s fresh <- measured input) is 1.6 (`gpu_jpm`: 1.1; push_sequence's `gpu_jsqm`: 0.93): the "
     "measured input, not the endpoint Jacobian, carries what the slots show. With the trust region "
     "(`gpu_jpma_kp_tr`, 500 episodes of seed 1) FBFM solves 50.4% to "
     "53.0% over kp 0.3 to 3 and peaks at kp 100 (62.4%, clipped 2.1%), which on 1000 fresh episodes "
     "(`gpu_jpma_seed2_tr100`) solves 55.3% against RTC's 26.4% and NONE's 26.8% (p 3.2e-57 and 1.3e-53; clipped "
     "2.2%, largest action norm 1.7 against RTC's 2.2); its screen there is 0.67 of RTC's oracle distance "
     "(`push_joint_rv_gpu_jpma_kicked_tr100`; `gpu_jpm` at kp 316 with the trust region: 0.74). Over the delay "
     "(`delays/push_joint_d*`) every method solves 100.0% at d = 1 and 2; at d = 4 RTC leads NONE (91.4% against "
     "89.1%, "
     "where `gpu_jpm`'s RTC trailed it by 9.3 points) and FBFM leads both (94.4%, p 0.0064 and 6.9e-6). `gpu_jpma` "
     "is shipped as `checkpoints/push_joint.ckpt` (headline "
     "cell `headline/cpu_eval_push_joint`); its recipe trains on the CPU: `cpu_jpma`, on one core for 38 minutes "
     "(97k steps on `cpu_jpm`'s sets, the other core busy), solves 44.1% with FBFM against RTC's 24.7% and NONE's "
     "24.7% (p 1.4e-31 and 7.3e-31; synchronous 99.9%). On ball_stop the switch does not rescue the recipe: `gpu_jbra` "
     "(`gpu_jbmo` with it) keeps 23.7% synchronous (`gpu_jbmo`: 20.0%), and on `cpu_ocr`'s set (`gpu_jbc`, 46.4%) "
     "it gives 48.6% (`gpu_jbca`) while FBFM trails RTC by 3.1 and 6.4 points (p 0.0085 and 2.7e-9). The width "
     "does more: at 384 (the shipped ball_stop joint model's; the arms above are 256 wide) `gpu_jbca`'s recipe "
     "keeps 77.9% (`gpu_jbw`) and with a quarter of the forks observed windows 80.8% (`gpu_jbw25`), still under "
     "the 85% bar, and FBFM trails RTC there too (27.4% against 31.8%, p 0.00018; 28.2% against 31.8%, p 0.0049). "
     "Not telling the model o (`gpu_jbw25_untold`, method `fbfm_untold`) removes that loss (32.1% against RTC's "
     "31.8%, p 0.86) and leaves no gain."
     "\n\n"
     "push_sequence. `gpu_jpm`'s recipe on push_sequence sets built as push's (`gpu_jsqm`, 1000 episodes per set, "
     "100k steps on an H200) keeps 83.0% synchronous (the step-layout model it replaces: 88.4%) and FBFM solves "
     "6.6% against RTC's 1.2% and NONE's 1.2% (p 1.8e-11 and 9e-11), and 7.3% against 1.2% and 1.1% on fresh "
     "episodes (`gpu_jsqm_seed2`, p 3.9e-12 and 1e-12). With the trust region (`gpu_jsqm_kp_tr`, seed 1) it "
     "climbs from 5.6% at kp 1 to 15.4% at kp 316 with its largest action norm at 1.7 to 1.8, and on 1000 fresh "
     "episodes at kp 316 (`gpu_jsqm_seed2_tr316`) solves 16.0% against RTC's 1.0% and NONE's 1.1% (p 8.1e-39 and "
     "5.2e-37). The stage-wise recipe of `cpu_po` on the same "
     "sets (`gpu_ssqm`) has FBFM at 8.4% against RTC's 1.0% and NONE's 1.6% (p 3.9e-16 and 1.7e-13) but keeps "
     "78.8% synchronous, under the task's 80% bar. `gpu_jsqm` is shipped "
     "as `checkpoints/push_sequence_joint.ckpt` (headline cell `headline/cpu_eval_push_sequence_joint`; the "
     "step-layout model it replaces and its record are in `results/step_gpu/`)."
     "\n\n"
     "Stage-wise reactions trained where a clean slot shows the kick. A stage-wise action flow trained with "
     "`--context-splice` meets, in a spliced window, the state flow's prediction past a random offset r, a "
     "context that shows no kick there, while its labels still react to the kick the chunk holds. "
     "`fbfm train --revealed-actions` on such a flow trains an action past a kick's step only where a clean slot "
     "(offset <= r, after the kick) shows it, as FBFM's refresh shows the measured slots and predicts the rest. "
     "In one H100 call of four concurrent arms (200k steps planned, ended by the call's budget at 130k to 134k): "
     "on push, `cpu_po`'s recipe (`gpu_spo2`, 134k steps) solves 36.9% with FBFM against RTC's 28.6% and NONE's "
     "29.4%, and with the option (`gpu_spoa`) 43.7% against 30.4% and 34.6% (+13.3 and +9.1 points, p 2.4e-19 "
     "and 1.6e-8; synchronous 100.0%), on fresh episodes (`gpu_spoa_seed2`) 43.5% against 33.6% and 36.5% "
     "(+9.9 and +7.0, p 1.5e-13 and 2.2e-6): every delayed method gains, NONE about as much as FBFM, so the "
     "margin over NONE stays under the issue's 10 points, as `cpu_po`'s did on fresh episodes (+8.4); under the "
     "state clock (`gpu_spoa_state_clock`) FBFM solves 94.2%, and 94.4% on fresh "
     "episodes (`cpu_po`: 86.3% and 84.1%); its kicked screen's oracle "
     "ratio is 0.71 under the lockstep clock (`cpu_po`: 0.77) and 0.40 under the state clock (0.44). "
     "`cpu_po` stays the shipped stage-wise push model (the larger margin over "
     "NONE). On push_sequence the option lifts `gpu_ssqm`'s synchronous success from 78.8% to 83.5% (`gpu_ssqa`, "
     "130k steps) with FBFM at 7.4% against RTC's 1.8% and NONE's 2.3% (p 4.1e-10 and 5e-8) and "
     "7.5% against 0.8% and 2.4% on fresh episodes (`gpu_ssqa_seed2`, p 3.2e-15 and 2e-7; synchronous "
     "83.6%; its kicked screen: 0.77 of RTC's oracle distance, `cpu_sqo`'s 0.83); `gpu_ssqa` is shipped "
     "as `checkpoints/push_sequence_stagewise.ckpt` (headline cell "
     "`headline/cpu_eval_push_sequence_stagewise`: FBFM 7.2% against RTC's 1.8%, RTC-exp's 1.4%, BID's 2.0% and "
     "NONE's 2.3%, where the step-layout model it replaces, now in `results/step_gpu/`, had FBFM under NONE, 4.8% "
     "against 5.4%). On one core of the 2-core CPU (the other running the test suite) the recipe does not reach "
     "that: `cpu_ssqa`, 51k steps in 43 minutes on its sets generated again there, keeps 43.8% synchronous (FBFM "
     "1.8% against RTC's 0.5% and NONE's 0.4%). As a background job with both cores, on a fresh machine (its sets "
     "generated again, 5 minutes, then 140k steps in 64 minutes), it does: `cpu_ssqb` ends at validation loss 0.098 "
     "(`gpu_ssqa`: 0.096) and keeps 81.7% synchronous, FBFM 4.7% against RTC's 1.4% and NONE's 1.4% (p 1.3e-5 "
     "each). The joint push_sequence model's recipe (`gpu_jsqm`) on the same sets and cores, `cpu_jsqm`, trains its "
     "100k steps in 24 minutes to validation loss 0.072 (`gpu_jsqm`: 0.069): 81.6% synchronous, FBFM 6.4% against "
     "RTC's 0.7% and NONE's 0.2% (p 1.3e-12 and 6e-17). On ball_stop the stage-wise revealed recipe at width 384 "
     "on `gpu_jbw25`'s set (`gpu_sbwa`, "
     "98k steps) keeps 70.7% synchronous and FBFM trails RTC by 6.3 points (26.2% against 32.5%, p 7e-8), "
     "clipping 4.8% of action coordinates against RTC's 1.2%: as in every ball_stop arm, FBFM's feedback drives "
     "the actions past their range there."),
    ("slot_errors", "Where the states FBFM corrects go: the predicted-state error per slot, calm and kicked",
     "`benchmarks.outcome_split` on the headline stores (its records here, `--out`, so that the headline campaign "
     "stays the grid; the stage-wise ball_stop store is of the step-layout model shipped then, now in "
     "`results/step_gpu/`) splits each method's predicted-state error by slot, the MSE of a chunk's i-th state slot "
     "against the latent realized 4(i + 1) steps after the chunk's launch, over the episodes without a kick and "
     "the kicked ones. Without a kick the world is deterministic given the committed actions, yet delay 8 costs "
     "every delayed method most of the synchronous success: over ball_stop's 496 calm episodes the joint model "
     "solves 92.9% synchronously, 48.4% with NONE, 47.6% with RTC and 47.2% with FBFM; over push's 505, 100.0%, "
     "26.1%, 27.9% and 52.1%. On both joint models FBFM brings the two slots realized within the delay (offsets "
     "4 and 8) to the synchronous chunk's error (ball_stop 0.017 and 0.029 against the synchronous 0.009 and "
     "0.017 and RTC's 0.029 and 0.051; push 0.003 and 0.007 against 0.004 and 0.006, RTC 0.027 and 0.052) and "
     "leaves the later slots where RTC's are (offsets 20 and 24: ball_stop 0.124 and 0.134 against 0.125 and "
     "0.132; push 0.149 and 0.110 against 0.142 and 0.103): the guidance corrects what is measured, and the flow "
     "carries the correction no further into the states it predicts. Push's fresh actions turn it into success "
     "(+24.2 points over RTC in calm episodes) through the measured input of section 'revealed'; ball_stop's "
     "shipped joint model, trained on calm chunks without that input, does not (-0.4): its fresh actions do not "
     "act on states corrected to the synchronous chunk's accuracy, which is the measured reason why its delayed "
     "methods land together. The stage-wise models correct only the slot at offset 4 (ball_stop 0.037 against "
     "NONE's 0.130; push 0.006 against 0.121): under the lockstep clock the state flow's solve ends before the "
     "state at offset 8 = d is realized, and that slot stays near NONE's (0.277 against 0.289; push 0.123 against "
     "0.175). The stage-wise push model's later slots are worse under FBFM than under NONE (offsets 20 and 24: "
     "0.217 and 0.169 against 0.176 and 0.124) while its calm success is higher (37.2% against 27.3%): what the "
     "action flow reads from the measured slots, not the far predicted states, carries its gain. In a calm "
     "training window the measured slots hold nothing that the history and the committed prefix do not imply, so "
     "a flow is free to ignore them. `fbfm train --history-noise S` gives the flow that reads them a noisier "
     "history in the windows shown one, so that at some draws they are the surer source; on the shipped push joint "
     "model's recipe trained on one CPU core (`cpu_jpma`, 97k steps in 38 minutes: FBFM 44.1% against RTC's 24.7%) "
     "it removes FBFM's whole gain: with S = 0.5 and 1 (`revealed/cpu_jpmah05`, `cpu_jpmah1`, 89k steps in the "
     "same 38 minutes, two at a time) FBFM solves 23.8% and 24.3% against RTC's 24.1% and 25.2% and NONE's 24.2% "
     "and 24.0%, 24.6% and 24.0% of the calm episodes (`cpu_jpma`: 44.6%), with the synchronous chunk kept "
     "(100.0%, 99.9%). The measured slots stay corrected (offset 4: 0.007 and 0.004; `cpu_jpma` 0.003) and the "
     "later ones get worse (offset 16: 0.079 and 0.078 against 0.056): a flow taught to distrust its history "
     "where measurements come loses what the history told it, so the measured slots help these models beside the "
     "history, not instead of it. The option stays for experiments; no shipped model uses it."),
    ("grid", "The grid on the earlier checkpoints (the A/B baseline)",
     "Every method on the checkpoints shipped before the push models were retrained (the push ones are kept in "
     "`results/grid/checkpoints/`, trained on windows of the noisy trajectory), delay 8, execution horizon 8, "
     "chunks of 24 actions, 10 Euler steps, DreamZero's lockstep clock, task-default disturbances."),
    ("gain_search", "Gain search (kp bisection and the p_z screen)",
     "`fbfm sweep --param kp --bisect N` is the paper's log bisection, all values of a round in one compile; "
     "`--param p_z` screens the paper's rules and explicit values."),
    ("gain_confirm", "The selected gain on fresh episodes",
     "The gain the search selected on push, re-run on episodes it was not selected on (another seed)."),
    ("grid_cpu", "The grid on the CPU", "The same comparison with fewer episodes on a CPU."),
    ("grid_push_sequence", "push_sequence on the shipped checkpoints",
     "The shipped push_sequence models, at the default gain and at push's selected gain."),
    ("prediction", "Prediction: the ball_collision coverage ablation",
     "`fbfm predict`: the world model predicts both balls' paths while FBFM feeds it the first N observed "
     "state slots; the error of the predicted ball centres per slot, inside and after the covered prefix."),
    ("mechanism", "Mechanism (`fbfm mechanism`, Section 5.2)",
     "On held-out demonstration windows: how far the stage-wise model's fresh actions move when its state context "
     "switches, against the rounding floor of repeating the same context; and the joint model's action correction "
     "that comes from a state residual alone."),
    ("jacobian_reuse", "Jacobian reuse in the closed loop",
     "`--native-every 2`: the model at every second solver step, its velocity and endpoint Jacobian reused in "
     "between (App. C); to be read against the same episodes in `grid_cpu` with `fbfm compare`."),
    ("attention_layouts", "Attention layouts decide the same episodes",
     "The same evaluation with attention tokens-first and heads-first; pair them with `fbfm compare`."),
    ("coupling", "Coupling: do the fresh actions read their chunk's states?",
     "`fbfm coupling`: the endpoint-Jacobian blocks of the fresh actions (those that execute after the delay) "
     "with respect to the observed state slots and the committed prefix, and each method's distance from the "
     "delay-free replan over launch states of disturbed rollouts. A model whose fresh actions ignore their "
     "chunk's states gives FBFM nothing to act through (eq. fbfm-guided-field). Runs named `*_kicked` give every "
     "launch a kick of its own inside the delay (`--kick-in-delay`): the case FBFM is for, where the observed "
     "states tell what the history cannot, and where the oracle distance stands well above the seed spread. "
     "Runs named `ceiling_*` add two arms that split FBFM's shortfall: FBFM instant (every observation released "
     "before the first evaluation: what is left is the model's, not the clock's) and, for stage-wise models, "
     "exact context (the native action flow given a state context right in every slot: the realised latents, "
     "then the delay-free replan's own predicted states, so it may fall below the seed spread, which also "
     "counts the replans' different states). Exact context at the seed spread while FBFM instant stays near RTC "
     "puts the shortfall in the state flow, which does not carry what the observed slots reveal on to the later "
     "slots. A third arm, inpaint, sets the observed slots on their straight path to the observation before every "
     "state evaluation instead of guiding them: if it stays near FBFM instant, the state flow does not read "
     "in-chunk states as conditions at all, and only a model trained to (or the history, as the replan does) "
     "carries them. Runs ending in `_t0` screen at `--temperature 0` (section 'Low-temperature sampling'): "
     "the replan is then one chunk (seed spread 0), so every distance is the method's own systematic gap from "
     "the delay-free replan."),
    ("models_listen", "Self-consistent chunks: the shipped joint models fine-tuned",
     "The shipped joint checkpoints, warm-started and trained further on self-consistent chunks (`fbfm data`'s "
     "default recipe: forks of the simulator at visited states, stale-prefix forks), against the shipped ones on "
     "the same paired episodes; the checkpoints are in `results/models_listen/checkpoints/`."),
    ("fork_kicks", "Self-consistent chunks with kicks inside the forks",
     "The shipped joint checkpoints fine-tuned with `models_listen`'s command and time budget on chunks in which a "
     "quarter of the forks get a kick of their own in their first 8 steps (`fbfm data --fork-kick-prob 0.25`): "
     "the states FBFM observes during the delay then carry what the history cannot tell. The paired rows under "
     "'Paired checks across stores' set them against `models_listen` on the same episodes."),
    ("flat_cpu", "A model that trains on the CPU: the flat layout from scratch",
     "Joint models of the flat layout (`fbfm train --token-layout flat`: the chunk, its history and goal as one "
     "vector through adaLN-Zero MLP blocks, 3M parameters) trained from scratch on one core each of the 2-core "
     "machine within 80 minutes, on self-consistent chunks of which half carry fork kicks (the `models_listen` and "
     "`fork_kicks` data together: an eighth of the forks kicked); evaluated on the episodes of `fork_kicks`. "
     "A stage-wise push model of the same layout (2.3M parameters, 67 minutes on the 2 cores) beside them, and a "
     "stage-wise ball_stop model (71 minutes on one core while the other trained a world model). "
     "The training records hold each run's command, data and wall time."),
    ("flat_gpu", "The flat models trained on a GPU: the grid over delays",
     "The four flat models of `flat_cpu`'s recipe (self-consistent chunks, half of them with fork kicks), trained "
     "from scratch as four concurrent processes on one H100 within one 10-minute call "
     "(`benchmarks/gpu_retrain_flat.sh`): about nine times the CPU runs' optimiser steps at twice their batch. "
     "1000 paired episodes per cell, disturbed, at delays 1, 2, 4 and 8 (execution s = d), with kp 10 at delay 8, "
     "and delay 4 again at kp 0.3 and on a second seed. At d = 1 and 2 no state slot is realised within the delay "
     "(stride 4), so FBFM is RTC there; for a stage-wise model at d = 4 the slot is realised only after the "
     "state flow, so FBFM acts through the action flow's refreshed context (eq. state-context-refresh) and kp "
     "changes nothing. `sync` waits for every chunk and executes s = 8 of it. The two push models are now the "
     "shipped `checkpoints/push_*.ckpt`; the ball_stop ones stay in `results/flat_gpu/checkpoints/`."),
    ("step_gpu", "The step-layout models that the flat ones replaced",
     "The grid's cells of the step-layout models shipped before the flat ones: push_sequence joint and stage-wise "
     "(replaced by `gpu_jsqm` and `gpu_ssqa`, section 'push and ball_stop: a state flow trained on the kicks...') "
     "and ball_stop stage-wise (replaced by `calm0_stagewise384`, section 'ball_stop: which variance...'), kept "
     "with their manifest entries and training logs in `results/step_gpu/checkpoints/`: the A/B baseline of the "
     "retrain."),
    ("world_cpu", "A world model that trains on the CPU",
     "The ball_collision world model in the flat layout (`fbfm train --arch world --token-layout flat`, 1.4M "
     "parameters) trained from scratch on one core of the 2-core machine in 47 minutes on the shipped model's "
     "data command (2000 episodes), now the shipped `checkpoints/ball_collision_world.ckpt`, against the "
     "slot-layout model it replaced (trained on an H100, kept in `results/world_cpu/slot_checkpoints/`) in the "
     "same `fbfm predict` protocol on the CPU: 256 episodes, launch at step 40, 20 solver steps, uniform clock, "
     "the first 0, 10, 20 or 30 slots observed."),
    ("sw_kicks", "The stage-wise model fine-tuned on kicked forks",
     "The stage-wise push checkpoint shipped then, whose action flow reads the refreshed states most of all the models "
     "here, warm-started on the `models_listen` and `fork_kicks` chunks together (one eighth of the forks kicked) "
     "for 52 minutes on one core, against the shipped one on the same 300 paired episodes (disturbed, delay 8, "
     "kp 1). The coupling screens of both are under 'Coupling' (`shipped_push_stagewise_kicked*`, "
     "`kicked_push_stagewise*`); kp 3 and 10 there show that the shipped model's FBFM saturates by kp 1."),
    ("retrain_scratch", "Self-consistent chunks from scratch at a tenth of the samples",
     "Models trained from scratch on self-consistent chunks (slot tokens) with a tenth of the shipped models' "
     "training samples: what such a budget buys in the closed loop."),
]


def findings_page(root: pathlib.Path) -> str:
    out = ["# Findings", "", "Generated by `python -m benchmarks.report` from the records under `results/`; every "
           "number below is read from the record linked next to it.", ""]
    number = {}
    for name, heading, text in _FINDINGS:
        camp = Campaign(root, name)
        if not camp.runs:
            continue
        number[name] = len(number) + 1
        out += [f"## {number[name]}. {heading}", "", text, ""]
        if name == HEADLINE_CAMPAIGN:
            out += headline_table(root, depth=1) + ["", "How to read it:", ""] + grid_reading(root)
        if name == "gain_search":
            out += gain_reading(root)
        if name == "gains":
            out += safeguard_reading(root)
        if name == "steps":
            out += steps_reading(root)
        for run in camp.runs:
            out += run_section(camp, run)
    out += [f"## {len(number) + 1}. Paired checks across stores", "",
            "Fork kicks and the CPU-trained flat models against the fine-tune without kicks, Jacobian reuse and the "
            "attention layouts against the default program, on the same episodes:", ""]
    out += paired_rows(root, FINDINGS_PAIRS)
    sources = ", ".join(str(number[n]) for n in ("gain_search", "prediction", "mechanism") if n in number)
    out += [f"## {len(number) + 2}. Beside the paper's figures", "",
            f"The paper's column quotes the paper; ours reads the records of sections {sources}.", ""]
    return "\n".join(out + paper_table(root))


def _stages(entry: dict) -> list[dict]:
    return entry.get("stages") or [dict(entry, stage=1)]


def training_page(root: pathlib.Path, manifest_path: pathlib.Path) -> str:
    manifest = json.loads(manifest_path.read_text())
    out = ["# Training record", "", "Generated by `python -m benchmarks.report` from "
           f"{link('checkpoints/manifest.json')} (per checkpoint and stage: data, steps, losses, device, wall time, "
           "command) and the evaluations under `results/`. Each stage's loss curve is in "
           f"{link('checkpoints/train_logs', 'checkpoints/train_logs/')}.", "",
           "## Shipped checkpoints", "",
           "| checkpoint | task | model | parameters | stages | steps | final validation loss | condition map |",
           "|---|---|---|---|---|---|---|---|"]
    for name, e in manifest["checkpoints"].items():
        out.append(f"| {name} | {e['task']} | {e['arch']} | {e['params']:,} | {len(_stages(e))} | {e['steps']:,} | "
                   f"{num(e['final_val_loss'], 4)} | {e['model_config'].get('condition_map', 'identity')} |")
    out.append("")
    for name, e in manifest["checkpoints"].items():
        out += [f"### {name}", "", "| stage | steps | batch | device | JAX | wall s | steps / s | validation loss | "
                "date |", "|---|---|---|---|---|---|---|---|---|"]
        stages = _stages(e)
        out += [f"| {s['stage']} | {s['steps']:,} | {s.get('batch_size', '')} | {s['device']} | {s.get('jax', '')} | "
                f"{num(s['wall_s'], 0)} | {num(s.get('steps_per_s', ''), 1)} | {num(s['final_val_loss'], 4)} | "
                f"{s['date']} |" for s in stages]
        out += [""] + [f"- stage {s['stage']}: `{s['command']}`" + (f"; {s['note']}" if s.get("note") else "")
                       + (f" (code: {s['code']})" if s.get("code") else "") for s in stages] + [""]
    out += competence_section(root)
    out += ["## Each stage against the one before", "", "A stage was shipped only where it beat the one before on "
            "the same undisturbed paired episodes:", ""]
    out += paired_rows(root, TRAINING_PAIRS)
    for name, heading in (("stage_checks", "Evaluations of intermediate and candidate checkpoints"),
                          ("competence_stage1", "The stage-1 checkpoints")):
        camp = Campaign(root, name)
        if camp.runs:
            out += [f"## {heading}", ""]
            for run in camp.runs:
                out += run_section(camp, run)
    diag = Campaign(root, "diagnose_push_sequence")
    if diag.runs:
        keys = [k for k, v in next(iter(diag.runs.values())).items() if isinstance(v, (int, float))]
        out += ["## Where push_sequence failed (`python -m benchmarks.diagnose_push_sequence`)", "",
                "| quantity | " + " | ".join(diag.runs) + " |", "|---|" + "---|" * len(diag.runs)]
        out += [f"| {k} | " + " | ".join(num(r.get(k, ""), 3) for r in diag.runs.values()) + " |" for k in keys]
        out += [""] + [f"- {link(diag.rel(run), run)}: {provenance(r)}" for run, r in diag.runs.items()] + [""]
    cost = Campaign(root, "training_cost")
    for run, r in cost.runs.items():
        batch = r["train_config"]["batch_size"]
        # Records from before the layout field hold the step layout (models.config.WAMConfig's default).
        derived = {"token_layout": r["model_config"].get("token_layout", "step"), "batch_size": batch,
                   "windows_per_s": round(r["steps_per_s"] * batch, 1)}
        out += [f"## Training cost: {run}", ""] + ([r["purpose"], ""] if r.get("purpose") else []) + scalar_table(
            r | derived, ["task", "arch", "token_layout", "batch_size", "steps", "params",
                          "compile_and_first_call_s", "steps_per_s", "windows_per_s"])
        out += [f"Record {link(cost.rel(run))}; {provenance(r)}.", ""]
    return "\n".join(out)


def competence_section(root: pathlib.Path) -> list[str]:
    """Synchronous and NONE success without disturbances per cell, from the record of the shipped checkpoint."""
    camp, ship = Campaign(root, "competence"), shipped(root)
    cells = {}
    for run, record in camp.runs.items():
        used = camp.checkpoints(run)
        for key, methods in cells_of(record, camp.csv_rows(run) or record["rows"]).items():
            if used.get(f"{key[0]}_{key[1]}") == ship.get(f"{key[0]}_{key[1]}"):
                cells[key] = dict(methods, _run=run)
    if not cells:
        return []
    out = ["## Competence", "", "The bar: 80% of undisturbed episodes solved synchronously with the execution "
           "horizon of the delayed methods. Each cell from the record whose store names the shipped checkpoint "
           "by its hash.", "",
           "| task | model | sync % [95% CI] | NONE % | episodes | record |", "|---|---|---|---|---|---|"]
    for (task, arch), c in sorted(cells.items(), key=lambda kv: (TASK_ORDER.index(kv[0][0]), kv[0][1])):
        none = f"{100 * float(c['none']['success']):.1f}" if "none" in c else ""
        out.append(f"| {task} | {arch} | {pct(c['sync'])} | {none} | {int(float(c['sync']['episodes']))} | "
                   f"{link(camp.rel(c['_run']), c['_run'])} |")
    missing = sorted(set(ship) - {f"{t}_{a}" for t, a in cells} - {"ball_collision_world"})
    out += [f"| {name} | | no competence record names the shipped checkpoint | | | |" for name in missing]
    return out + [""] + [f"- {link(camp.rel(run), run)}: {provenance(r)}" for run, r in camp.runs.items()] + [""]


def index_page(root: pathlib.Path, pages: dict[str, str]) -> str:
    """Every campaign under results/, its runs and the pages that link them."""
    out = ["# Results index", "", "Generated by `python -m benchmarks.report`. A campaign is a folder "
           "`results/<campaign>/`; each run has its record `<run>.json` (configuration and provenance), usually "
           "`<run>.csv` and `<run>.png`, and for evaluations its episode store `<run>/`, which "
           "`fbfm compare --a STORE --b STORE` pairs episode by episode.", ""]
    ship = shipped(root)
    out += ["The checkpoints column compares the hashes an evaluation store recorded with the shipped files "
            "in `checkpoints/` (runs without a store cannot say).", ""]
    for name in campaigns(root):
        camp = Campaign(root, name)
        if not camp.runs:
            continue
        out += [f"## {name}", "", "| run | kind | device | date | checkpoints | files | linked from |",
                "|---|---|---|---|---|---|---|"]
        for run, r in camp.runs.items():
            p = r.get("provenance", {})
            files = [link(camp.rel(run), "json")]
            files += [link(camp.rel(run, s), s[1:]) for s in (".csv", ".png")
                      if camp.has(run, s)]
            loss = run.removesuffix("_train") + "_loss"
            files += [link(camp.rel(run, s).replace(run + s, loss + s), f"loss {s[1:]}") for s in (".csv", ".png")
                      if kind(r) == "training" and (camp.home[run] / f"{loss}{s}").is_file()]
            store = camp.store(run)
            files += [link(store, "store")] if store else []
            cited = [page for page, text in pages.items() if camp.rel(run) in text]
            out.append(f"| {run} | {kind(r)} | {p.get('device', r.get('device', ''))} | {p.get('date', '')} | "
                       f"{checkpoint_note(camp, run, ship)} | {', '.join(files)} | {', '.join(cited)} |")
        out.append("")
    loose = sorted(p.name for p in root.iterdir() if p.is_file())
    return "\n".join(out + ([f"Files outside any campaign: {', '.join(loose)}", ""] if loose else []))


HEADLINE_START, HEADLINE_END = "<!-- headline:start -->", "<!-- headline:end -->"


def with_headline(readme: str, root: pathlib.Path) -> str:
    """The README with its headline block replaced by the generated table."""
    start, end = readme.find(HEADLINE_START), readme.find(HEADLINE_END)
    if start < 0 or end < start:
        raise ValueError(f"README.md must hold the markers {HEADLINE_START} and {HEADLINE_END} in that order")
    block = "\n".join([HEADLINE_START] + headline_table(root, depth=0) + [""])
    return readme[:start] + block + readme[end:]


# Paired comparisons of two stores on the same episodes, as `fbfm compare --a A --b B --cell C --method M`
# computes them: (A, B, cell, method, what B changes against A); A and B are campaign/run.
FINDINGS_PAIRS = [
    *(("observed/obs_stagewise", "measured/sm_told_stagewise", "ball_stop/stagewise", method,
       "state flow reads the measured slots") for method in ("sync", "none", "rtc", "fbfm")),
    *(("recipe_ab/calm0_stagewise", "measured/calm0_splice_stagewise", "ball_stop/stagewise", method,
       "action flow trained on spliced contexts") for method in ("sync", "none", "rtc", "fbfm")),
    *(("splice/c0", f"splice/c0_{f}", "ball_stop/stagewise", method, f"splice fraction {frac}, same budget")
      for f, frac in (("f25", "1/4"), ("f50", "1/2")) for method in ("sync", "rtc", "fbfm")),
    *(("recipe_ab/calm0_stagewise", "splice/cpu_calm0_f25", "ball_stop/stagewise", method,
       "a quarter of the contexts spliced, CPU") for method in ("sync", "rtc", "fbfm")),
    *(("splice/p0", f"splice/p_{f}", "push/stagewise", "fbfm", f"splice fraction {frac}, same budget")
      for f, frac in (("f25", "1/4"), ("f50", "1/2"))),
    *(("splice/sm_f25", "revealed/cpu_ocr", "ball_stop/stagewise", method, "calm prefixes, revealed-only, CPU")
      for method in ("sync", "rtc", "fbfm")),
    *(("splice/p_f50", "revealed/cpu_po", "push/stagewise", method, "observed windows, measured input, revealed-only")
      for method in ("sync", "none", "rtc", "fbfm")),
    ("splice/p_f50_state_clock", "revealed/cpu_po_state_clock", "push/stagewise", "fbfm",
     "observed windows, measured input, revealed-only; state clock"),
    *(("models_listen/finetuned_joint", "fork_kicks/kicked_joint", f"{task}/joint", method, "fork kicks")
      for task in ("push", "ball_stop") for method in ("sync", "none", "rtc", "fbfm")),
    *(("models_listen/finetuned_joint", "flat_cpu/flat_joint", f"{task}/joint", method, "flat, CPU-trained")
      for task in ("push", "ball_stop") for method in ("sync", "none", "rtc", "fbfm")),
    *(("sw_kicks/shipped_push_stagewise", "sw_kicks/kicked_push_stagewise", "push/stagewise", method,
       "stage-wise, fork kicks") for method in ("sync", "none", "rtc", "fbfm")),
    ("grid_cpu/push_ball_stop", "jacobian_reuse/push", "push/joint", "rtc", "Jacobian reuse, RTC"),
    ("grid_cpu/push_ball_stop", "jacobian_reuse/push", "push/joint", "fbfm", "Jacobian reuse, FBFM"),
    ("grid_cpu/push_kp31.6", "jacobian_reuse/push_kp31.6", "push/joint", "fbfm", "Jacobian reuse, FBFM at kp 31.6"),
    ("attention_layouts/joint_tokens", "attention_layouts/joint_heads", "push/joint", "none", "heads-first, NONE"),
    ("attention_layouts/joint_tokens", "attention_layouts/joint_heads", "push/joint", "fbfm", "heads-first, FBFM"),
    ("attention_layouts/stagewise_tokens", "attention_layouts/stagewise_heads", "push/stagewise", "none",
     "heads-first, NONE"),
    ("attention_layouts/stagewise_tokens", "attention_layouts/stagewise_heads", "push/stagewise", "fbfm",
     "heads-first, FBFM"),
]
TRAINING_PAIRS = [
    ("competence_stage1/push_ball_stop", "competence/push_ball_stop", "push/joint", "sync", "stage 1 -> shipped"),
    ("competence_stage1/push_ball_stop", "competence/push_ball_stop", "push/stagewise", "sync", "stage 1 -> shipped"),
    ("competence_stage1/push_ball_stop", "competence/push_ball_stop", "ball_stop/joint", "sync",
     "stage 1 -> shipped"),
    ("competence_stage1/push_ball_stop", "competence/push_ball_stop", "ball_stop/stagewise", "sync",
     "stage 1 -> stage 3"),
    ("competence/push_ball_stop", "competence/ball_stop_stagewise", "ball_stop/stagewise", "sync",
     "stage 3 -> stage 4 (shipped until the flat model)"),
    ("competence/push_ball_stop", "stage_checks/ball_stop_stagewise_cpu_finetune", "ball_stop/stagewise", "sync",
     "stage 3 -> a CPU fine-tune (not shipped)"),
    ("competence_stage1/push_ball_stop", "stage_checks/push_joint_cpu_finetune", "push/joint", "sync",
     "stage 1 -> a CPU fine-tune (not shipped)"),
    ("competence_stage1/push_ball_stop", "stage_checks/push_stagewise_cpu_finetune", "push/stagewise", "sync",
     "stage 1 -> a CPU fine-tune (not shipped)"),
    ("competence_stage1/push_ball_stop", "stage_checks/push_sequence_joint_cpu_finetune", "push_sequence/joint",
     "sync", "stage 1 -> stage 2"),
    ("stage_checks/push_sequence_joint_cpu_finetune", "stage_checks/push_sequence_stage3", "push_sequence/joint",
     "sync", "stage 2 -> stage 3"),
    ("stage_checks/push_sequence_stage3", "stage_checks/push_sequence_joint_stage4", "push_sequence/joint", "sync",
     "stage 3 -> stage 4"),
    ("stage_checks/push_sequence_joint_stage4", "competence/push_sequence_goal_queue", "push_sequence/joint", "sync",
     "stage 4 -> goal-queue stages (shipped)"),
    ("competence_stage1/push_ball_stop", "stage_checks/push_sequence_stagewise_cpu_finetune",
     "push_sequence/stagewise", "sync", "stage 1 -> stage 2"),
    ("stage_checks/push_sequence_stagewise_cpu_finetune", "stage_checks/push_sequence_stage3",
     "push_sequence/stagewise", "sync", "stage 2 -> stage 3"),
    ("stage_checks/push_sequence_stage3", "competence/push_sequence_goal_queue", "push_sequence/stagewise", "sync",
     "stage 3 -> goal-queue stages"),
    ("competence/push_sequence_goal_queue", "competence/push_sequence_stagewise", "push_sequence/stagewise", "sync",
     "goal-queue stages -> four more GPU stages (shipped)"),
    ("competence/push_sequence_goal_queue", "stage_checks/push_sequence_stagewise_goal_queue_cpu_finetune",
     "push_sequence/stagewise", "sync", "goal-queue stages -> a CPU fine-tune (not shipped)"),
    ("stage_checks/push_sequence_stage3", "stage_checks/push_sequence_stagewise_stage4_recipe",
     "push_sequence/stagewise", "sync", "stage 3 -> the joint model's stage-4 recipe (not shipped)"),
    ("competence/push_sequence_goal_queue", "stage_checks/push_sequence_stagewise_steps20",
     "push_sequence/stagewise", "sync", "10 -> 20 solver steps per flow"),
]
