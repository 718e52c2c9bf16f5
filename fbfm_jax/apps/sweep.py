"""`fbfm sweep`: a gain, delay or encoder stride as a traced axis, every value in one compiled call.

A grid sweep stacks (values x episodes) rollout parameters into one batch, so
the whole sweep is one `vmap`ped program: no Python loop over values, one
compile. Every value runs the same episode keys, so values are paired.

`--param num_steps` sweeps the solver steps K per chunk, the length of the
solver's scan: a static shape, so each distinct K is its own program (one
compile per K, the values of one K in one batch), on the same episode keys.

`--bisect N` reproduces the paper's kp search (App. E): the log-range
endpoints and the unit gain first (one call), then N rounds that
each evaluate the geometric midpoint between the best point and its better
neighbour (one call each, all rounds sharing one compiled program).
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from typing import ClassVar, Literal

import numpy as np

from fbfm_jax import stats
from fbfm_jax.apps import eval as ev
from fbfm_jax.apps import flags, provenance, reporting, sharding, wiring
from fbfm_jax.apps import methods as M

PARAMS = ("kp", "p_z", "beta", "delay", "encoder_stride", "rho", "clip", "ki", "kd", "num_steps", "temperature")
INT_AXES = ("delay", "encoder_stride")
LOG_AXES = ("kp", "p_z", "beta", "rho", "clip")
NONNEG_AXES = ("ki", "kd")  # PID gains: 0 is the proportional law
STATIC_AXES = ("num_steps",)  # shapes of the program: one compile per distinct value
_EVAL_ACTION_STEPS = ev.RunFlags.action_steps  # fbfm eval's default, which --action-steps 0 stands for off num_steps


@dataclasses.dataclass(frozen=True)
class SweepConfig(ev.RunFlags):
    """Flags of `fbfm sweep`: one parameter swept as a traced axis, every value in one compiled call."""

    task: ev.config.Task = "push"
    """task to sweep on (a task with an agent)"""
    arch: ev.config.Arch = "joint"
    """model architecture"""
    method: ev.config.Method = "fbfm"
    """the method whose parameter is swept (see fbfm eval --help)"""
    param: Literal["kp", "p_z", "beta", "delay", "encoder_stride", "rho", "clip", "ki", "kd", "num_steps",
                   "temperature"] = "kp"
    """the swept parameter (num_steps: solver steps K per chunk, a static shape: one compile per distinct K)"""
    values: tuple[str, ...] = ("0.01", "0.1", "1", "10")
    """grid values, one or more: finite numbers > 0 for kp, p_z, beta, rho and clip (p_z also takes 1 / rms /
    l1), numbers >= 0 for ki and kd, integers >= 0 for delay and encoder_stride, integers in [1, 1000] for
    num_steps, numbers in [0, 10] for temperature"""
    action_steps: int = 0
    """solver steps of the stage-wise action flow: 0 (follow the state flow: with --param num_steps both flows
    take each swept K; with another --param, 10 as in fbfm eval) or an integer in [1, 1000], fixed (with
    --param num_steps only the state flow's K is then swept)"""
    bisect: int = 0
    """0: the grid of --values; N in [1, 50]: the paper's log bisection of a log axis over [lo, hi] in N rounds
    (not num_steps)"""
    lo: float = 1e-3
    """lower end of the bisection range: a finite number > 0, below --hi"""
    hi: float = 1e2
    """upper end of the bisection range: a finite number above --lo"""
    episodes: int = 64
    """paired episodes per value: an integer in [1, 10^7]"""
    name: str = "sweep"
    """run name: results go to OUT/NAME.json, .csv, .png and the store OUT/NAME/; a plain name (letters,
    digits, '-', '_', '.'; no '/')"""

    MIN_ACTION_STEPS: ClassVar[int] = 0  # --action-steps 0: the action flow follows (see `steps`)

    def __post_init__(self):
        super().__post_init__()
        ev.check_tasks((self.task,), "task")
        flags.choice("arch", self.arch, ev.config.Arch.__args__)
        M.check_methods((self.method,), "method")
        flags.choice("param", self.param, PARAMS)
        needs = {"rho": "trust_region", "clip": "clip"}.get(self.param)
        if needs and needs not in self.safeguard:
            raise flags.FlagError("param", f"{self.param} only with a --safeguard that includes {needs}; "
                                  f"--safeguard is {self.safeguard}", self.param)
        if self.clock_stages != "both" and self.arch != "stagewise":
            raise flags.FlagError("clock_stages", f"'both' unless --arch is stagewise (a stage-wise cell's option); "
                                  f"--arch is {self.arch}", self.clock_stages)
        flags.numbers(self, {"episodes": (1, ev.config.MAX_EPISODES, {"integer": True}),
                             "bisect": (0, 50, {"integer": True})})
        if self.bisect and self.param in STATIC_AXES:
            raise flags.FlagError("bisect", f"0 with --param {self.param} (a static shape, each value its own "
                                  "compile: list the values in --values)", self.bisect)
        if self.bisect:
            if self.param not in LOG_AXES:
                raise flags.FlagError("param", f"one of the log axes {', '.join(LOG_AXES)} with --bisect", self.param)
            flags.number("lo", self.lo, 0, None, lo_open=True)
            flags.number("hi", self.hi, self.lo, None, lo_open=True, what="above --lo")
        elif not self.values:
            raise flags.FlagError("values", "one or more values (or --bisect N)", "nothing")
        else:
            parse_values(self.param, self.values)


def parse_values(param: str, values) -> list[tuple[str, float | str]]:
    """(label, value) pairs; log axes need positive values; p_z may name a rule."""
    out = []
    for v in values:
        if param == "p_z" and v in ("1", "one", "rms", "l1"):
            out.append((v, v))
            continue
        if param in INT_AXES:
            allowed = f"integers >= 0 for {param}"
        elif param == "num_steps":
            allowed = f"integers in [1, {ev.config.MAX_STEPS}] for num_steps (solver steps per chunk)"
        elif param in NONNEG_AXES:
            allowed = f"finite numbers >= 0 for {param}"
        elif param == "temperature":
            allowed = f"numbers in [0, {ev.config.MAX_TEMPERATURE}] for temperature (the initial noise's scale)"
        else:
            allowed = f"finite numbers > 0 for {param} (a log axis)" + (", or 1 / rms / l1" if param == "p_z" else "")
        try:
            x = float(v)
        except ValueError:
            raise flags.FlagError("values", allowed, v) from None
        if not math.isfinite(x) or (param in LOG_AXES and not x > 0) or (param in NONNEG_AXES and x < 0) or (
                param in INT_AXES and (x != int(x) or x < 0)) or (
                param == "num_steps" and (x != int(x) or not 1 <= x <= ev.config.MAX_STEPS)) or (
                param == "temperature" and not 0 <= x <= ev.config.MAX_TEMPERATURE):
            raise flags.FlagError("values", allowed, v)
        out.append((v, x))
    return out


def steps(cfg: SweepConfig, value=None) -> tuple[int, int]:
    """(num_steps, action_steps) of the row of `value`: the spec's static solver lengths.

    With --param num_steps the value is the state flow's K and, unless --action-steps fixes it, the stage-wise
    action flow's too (a sweep of "the solver's steps" then changes the whole solve, as `fbfm eval --num-steps K
    --action-steps K`); otherwise --num-steps, and --action-steps with 0 as fbfm eval's default (so the other
    sweeps run, and resume, exactly as before 0 existed).
    """
    k = int(value) if cfg.param == "num_steps" and value is not None else cfg.num_steps
    return k, cfg.action_steps or (k if cfg.param == "num_steps" else _EVAL_ACTION_STEPS)


def by_steps(cfg: SweepConfig, points) -> list[tuple[tuple[int, int], list]]:
    """`points` [(label, value)] grouped by their `steps`, in first-seen order: one compiled program, one batch
    each (every point in one group unless num_steps is swept)."""
    groups: dict[tuple[int, int], list] = {}
    for lab, v in points:
        groups.setdefault(steps(cfg, v), []).append((lab, v))
    return list(groups.items())


def _execution(cfg: SweepConfig, delay: int) -> int:
    """The execution horizon s of a row with `delay`: --execution raised to cover the delay (s = delay at 0)."""
    return max(cfg.execution, delay, 1)


def protocols(cfg: SweepConfig, grid) -> list[tuple[int, int]]:
    """The (delay, execution) pairs the sweep runs, for `eval.check_protocol` (execution 0: s = delay)."""
    if cfg.param != "delay":
        return [(cfg.delay, cfg.execution)]
    return [(int(v), cfg.execution and _execution(cfg, int(v))) for _, v in grid]


def _row_params(cfg: SweepConfig, cell, value) -> tuple:
    ck = cell.ckpt.config
    delay = int(value) if cfg.param == "delay" else cfg.delay
    p_z = value if cfg.param == "p_z" else cfg.p_z
    p_z = M.resolve_p_z(str(p_z) if not isinstance(p_z, float) else repr(p_z), delay, ck.horizon,
                        ck.state_stride, ck.d_z, ck.d_a)
    kw = dict(delay=delay, execution=_execution(cfg, delay), kp=cfg.kp, p_z=p_z, p_a=cfg.p_a, beta=cfg.beta,
              encoder_stride=int(value) if cfg.param == "encoder_stride" else cfg.encoder_stride,
              temperature=cfg.temperature,
              **cfg.guard(pid=cfg.param in ("ki", "kd"), safeguard=cfg.param in ("rho", "clip")))
    if cfg.param in ("kp", "beta", "rho", "ki", "kd", "temperature"):
        kw[cfg.param] = float(value)
    if cfg.param == "clip":
        kw["clip"] = float(value)
    # The solver lengths are the spec's, not a rollout parameter: recorded beside kw for the row.
    shown = kw | dict(zip(("num_steps", "action_steps"), steps(cfg, value), strict=True)) \
        if cfg.param == "num_steps" else kw
    return M.method_params(cfg.method, ck.horizon, **kw), shown


def run(cfg: SweepConfig) -> dict:
    out = pathlib.Path(cfg.out)
    store = out / cfg.name
    grid = parse_values(cfg.param, cfg.values) if not cfg.bisect else []
    min_s = min([_execution(cfg, int(v)) for _, v in grid] if cfg.param == "delay" else [cfg.s])
    # The cell and the swept delays and strides are checked before the store exists: a bad value leaves nothing
    # behind that would refuse the corrected rerun of the same --name.
    strides = [int(v) for _, v in grid] if cfg.param == "encoder_stride" else [cfg.encoder_stride]
    base = steps(cfg)
    cell = ev.load_checked_cell(dataclasses.replace(cfg, num_steps=base[0], action_steps=base[1]), cfg.task,
                                cfg.arch, protocols(cfg, grid), min_s, strides)
    store.mkdir(parents=True, exist_ok=True)
    ev.store.check_resume(store, cfg)
    # One runner per static (num_steps, action_steps): each compiles its program once.
    runners = {base: ev.Runner(cell)}

    def runner_of(k: tuple[int, int]) -> ev.Runner:
        if k not in runners:
            runners[k] = ev.Runner(wiring.with_spec(cell, num_steps=k[0], action_steps=k[1]))
        return runners[k]
    keys = ev.episode_keys(cfg.seed, cfg.task, cfg.episodes)
    done: dict[str, dict] = {}

    main = sharding.is_main()  # process 0 owns the store; on several processes its reading decides for all

    def evaluate(points: list[tuple[str, float | str]]) -> None:
        stored = sharding.agree(np.array([(store / f"{_safe(lab)}.npz").is_file() for lab, _ in points], bool))
        todo = [(lab, v) for (lab, v), have in zip(points, stored, strict=True) if lab not in done and not have]
        for k, group in by_steps(cfg, todo):  # each shape's rows are stored as soon as its call returns
            rows = [_row_params(cfg, cell, v)[0] for _, v in group]
            for (lab, _), res in zip(group, runner_of(k)(rows, keys), strict=True):
                if main:
                    reporting.write_npz(store / f"{_safe(lab)}.npz", res)
        for lab, v in points:
            loaded = np.load(store / f"{_safe(lab)}.npz") if main else {}
            done[lab] = {"value": v, "kw": _row_params(cfg, cell, v)[1], **{f: loaded[f] for f in loaded}}

    def score(points):
        evaluate(points)
        # The bisection's next points follow from these scores: every process takes process 0's.
        rates = [float(np.mean(done[lab]["success"])) if main else 0.0 for lab, _ in points]
        return dict(zip([lab for lab, _ in points], sharding.agree(np.array(rates, np.float64)).tolist(), strict=True))

    if cfg.bisect:
        list(bisection(cfg.lo, cfg.hi, cfg.bisect, score))
    else:
        evaluate(grid)
    rows = summarize(cfg, done) if main else []
    from models.layers import attention_layout

    record = {"config": dataclasses.asdict(cfg), "provenance": provenance.record(),
              "attention": attention_layout("auto"), "rows": rows,  # the layout the models traced here
              "compiles": sum(r.compiles for r in runners.values()),
              "compile_s": sum(r.compile_s for r in runners.values()), "run_s": sum(r.run_s for r in runners.values()),
              "order": list(done)}
    if main:
        reporting.write_json(out / f"{cfg.name}.json", record)
        reporting.write_csv(out / f"{cfg.name}.csv", rows)
        plot(out / f"{cfg.name}.png", cfg, rows)
    return record


def bisection(lo: float, hi: float, rounds: int, score):
    """The paper's logarithmic screening: yields the points in evaluation order.

    `score(points)` evaluates [(label, value)] and returns {label: success}. Start:
    lo, the unit gain 1 (the geometric midpoint if 1 is outside (lo, hi)) and hi,
    as the paper's 0.001, 1, 100; each round: the geometric midpoint between the
    best point and its better-scoring neighbour (App. E, Table kp-screening).
    """
    centre = 1.0 if lo < 1.0 < hi else math.sqrt(lo * hi)
    pts = [(_label(x), x) for x in (lo, centre, hi)]
    scores = dict(score(pts))
    yield from pts
    values = {lab: x for lab, x in pts}
    for _ in range(rounds):
        order = sorted(values, key=values.get)
        best = max(order, key=lambda lab: (scores[lab], -abs(math.log(values[lab]))))
        i = order.index(best)
        nbrs = [order[j] for j in (i - 1, i + 1) if 0 <= j < len(order)]
        nbr = max(nbrs, key=lambda lab: scores[lab])
        x = math.sqrt(values[best] * values[nbr])
        pt = (_label(x), x)
        scores.update(score([pt]))
        values[pt[0]] = x
        yield pt


def _label(x: float) -> str:
    return f"{x:.6g}"


def _safe(label: str) -> str:
    return "v_" + label.replace("/", "_")


def summarize(cfg: SweepConfig, done: dict) -> list[dict]:
    best = max(done, key=lambda lab: np.mean(done[lab]["success"])) if done else None
    rows = []
    for lab, d in done.items():
        rs = stats.rate_summary(d["success"])
        ps = stats.paired_summary(done[best]["success"], d["success"])
        # A stage-wise num_steps row says which K its action flow took (the swept K, or --action-steps).
        action = {"action_steps": d["kw"]["action_steps"]} if cfg.param == "num_steps" and cfg.arch == "stagewise" \
            else {}
        rows.append({"param": cfg.param, "label": lab, "value": d["kw"].get(cfg.param, d["value"])
                     if cfg.param != "p_z" else d["kw"]["p_z"], **action, "successes": rs.successes, "episodes": rs.n,
                     "success": rs.rate, "ci_low": rs.low, "ci_high": rs.high,
                     "max_action_norm": float(np.max(d["max_action_norm"])),
                     "clipped_fraction": float(np.mean(d["clipped_fraction"])),
                     "p95_action_norm": float(np.percentile(d["max_action_norm"], 95)),
                     "mean_length": float(np.mean(d["length"])), "state_error": float(np.mean(d["state_error"])),
                     "correction_z": float(np.mean(d["correction_z"])),
                     "correction_a": float(np.mean(d["correction_a"])),
                     "rejected_updates": int(np.sum(d["rejected_updates"])),
                     "vs_best_p": ps.p_value, "vs_best_wins": ps.b_only, "vs_best_losses": ps.a_only})
    return rows


def plot(path: pathlib.Path, cfg: SweepConfig, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(rows, key=lambda r: r["value"])
    x = [r["value"] for r in rows]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(8, 3.2))
    a1.errorbar(x, [r["success"] for r in rows], yerr=[[max(0.0, r["success"] - r["ci_low"]) for r in rows],
                [max(0.0, r["ci_high"] - r["success"]) for r in rows]], marker="o", capsize=3)
    a1.set_ylabel("success (Wilson 95%)")
    a1.set_ylim(0, 1.05)
    a2.plot(x, [r["max_action_norm"] for r in rows], marker="o", label="max")
    a2.plot(x, [r["p95_action_norm"] for r in rows], marker="s", label="95th pct.")
    a2.set_ylabel("max executed action norm")
    a2.set_yscale("log")
    a2.legend(fontsize=8)
    for ax in (a1, a2):
        ax.set_xlabel(cfg.param)
        if cfg.param in LOG_AXES:
            ax.set_xscale("log")
        if cfg.param in STATIC_AXES:  # step counts: ticks at the swept integers
            ax.set_xticks(sorted(set(x)))
    fig.suptitle(f"{cfg.task}/{cfg.arch} {cfg.method}: sweep of {cfg.param} ({rows[0]['episodes']} paired episodes "
                 "per point)", fontsize=9)
    fig.tight_layout()
    reporting.save_figure(fig, path)
    plt.close(fig)


def main(cfg: SweepConfig) -> int:
    record = run(cfg)
    if not sharding.is_main():
        return 0
    print(reporting.table(record["rows"], ["label", "value", "successes", "episodes", "success", "ci_low", "ci_high",
                                           "vs_best_p", "max_action_norm", "p95_action_norm", "clipped_fraction",
                                           "state_error", "correction_z", "correction_a"]))
    print(f"\n{record['compiles']} compile(s), {record['compile_s']:.1f} s compile, {record['run_s']:.1f} s run; "
          f"wrote {cfg.out}/{cfg.name}.json, .csv, .png")
    print(json.dumps({"order": record["order"]}))
    return 0
