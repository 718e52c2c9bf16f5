"""The flags of `fbfm eval` (and the protocol flags `fbfm sweep` shares), and their checks.

Every field has a docstring: tyro prints it as the flag's help, with the allowed values or range. Every
value is checked in `__post_init__`, before a command writes anything (`fbfm_jax.apps.flags`); the checks
that need a checkpoint's chunk length (`check_protocol`) run once the cell is loaded, still before the
store exists.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, Literal

from fbfm_jax.apps import flags, wiring
from fbfm_jax.apps import methods as M
from fbfm_jax.rollout import MAX_TEMPERATURE  # the initial noise's largest scale

# Literal so that --help lists the choices; tests check them against sim.registry, fbfm_jax.clock and METHODS.
Task = Literal["push", "ball_stop", "push_sequence"]  # sim.registry.AGENT_TASKS: the tasks with an agent
Arch = Literal["joint", "stagewise"]
Method = Literal["sync", "none", "rtc", "rtc_exp", "bid", "fbfm", "fbfm_exp", "rtc_told",
                 "fbfm_untold", "fbfm_own_context"]  # methods.METHODS
Solver = Literal["euler", "ab2"]
ClockName = Literal["lockstep", "uniform", "block"]  # fbfm_jax.clock.CLOCKS
DType = Literal["float32", "bfloat16"]

DEFAULT_TASKS: tuple[Task, ...] = ("push",)
FULL_GRID = ("fbfm eval --tasks push ball_stop push_sequence --archs joint stagewise "
             "--methods sync none rtc rtc_exp bid fbfm --episodes 1000 --batch 500 --name full")
MAX_EPISODES = 10**7  # far above any run; keeps a typo from allocating the keys of 10^12 episodes
MAX_STEPS = 1000  # solver steps per chunk (the solver's scan length): far above any use


Safeguard = Literal["none", "trust_region", "clip", "trust_region+clip"]


def check_safeguard(cfg, clip_swept: bool = False) -> None:
    """`cfg.safeguard` one of the names, and `cfg.clip` > 0 whenever it clips (unless a sweep supplies it)."""
    flags.choice("safeguard", cfg.safeguard, ("none", "trust_region", "clip", "trust_region+clip"))
    if "clip" in cfg.safeguard and not cfg.clip > 0 and not clip_swept:
        raise flags.FlagError("clip", f"a finite number > 0 with --safeguard {cfg.safeguard}", cfg.clip)


def safeguard_args(cfg, carried: bool = False) -> dict:
    """The safeguard arguments of `samplers.guidance_params` (and `methods.method_params`) from `cfg`'s
    safeguard, rho and clip: none at the default, which leaves them out of the program, unless `carried`."""
    if not carried and cfg.safeguard == "none":
        return {}
    return dict(safeguard=cfg.safeguard, rho=cfg.rho, clip=cfg.clip or None)


@dataclasses.dataclass(frozen=True)
class RunFlags:
    """Flags shared by `fbfm eval` and `fbfm sweep`: protocol, guidance, solver, output."""

    delay: int = 8
    """committed actions executed while the next chunk is generated: an integer in [0, H/2] (H: the
    checkpoint's chunk length, 24 for the shipped ones)"""
    execution: int = 0
    """execution horizon s: 0 (s = delay, as in the paper) or an integer in [max(delay, 1), H - delay]"""
    disturb: str = "default"
    """task disturbances: 'default' (the task's), 'off', or task-config overrides 'key=number,...'"""
    kp: float = 1.0
    """proportional state gain of the feedback (eq. fbfm-guided-field): a finite number > 0"""
    p_z: str = "1"
    """state balance P_Z of the preconditioner: '1', 'rms', 'l1' (rules, App. B) or a finite number > 0"""
    p_a: float = 1.0
    """action balance P_A of the preconditioner: a finite number > 0"""
    beta: float = 10.0
    """cap of the guidance weight lambda(tau) (App. B): a finite number > 0"""
    safeguard: Safeguard = "none"
    """guard of the guided field at large gains (fbfm_jax.safeguard): none; trust_region (the correction's
    norm at most --rho times the native velocity's, per sample and modality block); clip (the guided
    endpoint's token norms at most --clip); or both"""
    rho: float = 1.0
    """trust-region radius, relative to the native velocity's norm: a finite number > 0"""
    clip: float = 0.0
    """endpoint token-norm bound of the clip safeguard, in model units: a finite number > 0 with
    --safeguard clip (0: none)"""
    ki: float = 0.0
    """integral gain of the PID feedback across solver steps (fbfm_jax.pid): a finite number >= 0"""
    kd: float = 0.0
    """derivative gain of the PID feedback across solver steps (fbfm_jax.pid): a finite number >= 0"""
    temperature: float = 1.0
    """scale of every chunk's initial noise: a number in [0, 10]; 1 samples the model's distribution, 0 runs
    the flow from the noise's mean (a chunk is then a deterministic function of its condition), between is
    low-temperature sampling"""
    num_steps: int = 10
    """solver steps (stage-wise: of the state flow): an integer in [1, 1000]"""
    action_steps: int = 10
    """solver steps of the stage-wise action flow: an integer in [1, 1000]"""
    solver: Solver = "euler"
    """flow solver: euler, or ab2 (two-step Adams-Bashforth reusing the previous evaluation)"""
    clock: ClockName = "lockstep"
    """release schedule of the executed transitions over the solve (fbfm_jax.clock.CLOCKS)"""
    clock_stages: Literal["both", "state"] = "both"
    """stage-wise cells: 'both' spreads the clock over the state and action flows, 'state' over the state
    flow only (the action flow starts with every transition released, LingBot-VA's video stage)"""
    encoder_stride: int = 0
    """rolling state target (App. C): e transitions between a window's observations and between a slot's
    refreshes, an integer in [0, H]; 0 installs each slot once at its time (right for the shipped models)"""
    native_every: int = 1
    """evaluate the model every n-th solver step, reusing its velocity and Jacobian in between: an integer
    in [1, 1000]"""
    dtype: DType = "float32"
    """model compute dtype (parameters and guidance scalars stay float32)"""
    seed: int = 0
    """seed of the episodes' initial states, disturbances and noise: an integer in [0, 2^31 - 1]"""
    name: str = "eval"
    """run name: results go to OUT/NAME.json, .csv, .png and the resumable store OUT/NAME/; a plain name
    (letters, digits, '-', '_', '.'; no '/')"""
    out: str = "results"
    """directory of the results"""
    checkpoints: str = str(wiring.DEFAULT_CHECKPOINTS)
    """directory holding TASK_ARCH.ckpt"""
    progress: bool = True
    """print progress lines (compiling, episode runs done, rate and ETA) to stderr"""

    # `fbfm sweep` also takes --action-steps 0: the action flow follows the swept num_steps.
    MIN_ACTION_STEPS: ClassVar[int] = 1

    def __post_init__(self):
        flags.finite_floats(self)
        flags.numbers(self, {
            "delay": (0, None, {"integer": True}), "execution": (0, None, {"integer": True}),
            "kp": (0, None, {"lo_open": True}), "p_a": (0, None, {"lo_open": True}),
            "beta": (0, None, {"lo_open": True}), "rho": (0, None, {"lo_open": True}),
            "clip": (0, None, {}), "ki": (0, None, {}), "kd": (0, None, {}),
            "temperature": (0, MAX_TEMPERATURE, {}),
            "num_steps": (1, MAX_STEPS, {"integer": True}),
            "action_steps": (self.MIN_ACTION_STEPS, MAX_STEPS, {"integer": True}),
            "encoder_stride": (0, None, {"integer": True}),
            "native_every": (1, 1000, {"integer": True}),
            "seed": (0, 2**31 - 1, {"integer": True}),
        })
        flags.choice("solver", self.solver, ("euler", "ab2"))
        flags.choice("clock", self.clock, ("lockstep", "uniform", "block"))
        flags.choice("clock_stages", self.clock_stages, ("both", "state"))
        flags.choice("dtype", self.dtype, ("float32", "bfloat16"))
        check_safeguard(self, clip_swept=getattr(self, "param", None) == "clip")
        M.parse_p_z(self.p_z)
        env_overrides(self.disturb)
        flags.plain_name("name", self.name)

    @property
    def s(self) -> int:
        return self.execution or max(self.delay, 1)

    def guard(self, pid: bool = False, safeguard: bool = False) -> dict:
        """The safeguard and PID arguments of `methods.method_params`: compiled out at their defaults (the
        program, hence every stored result, is then the one before them), carried when set or when `pid` /
        `safeguard` asks (the rows of one sweep over ki, kd, rho or clip must all carry them)."""
        kw = safeguard_args(self, carried=safeguard)
        if pid or self.ki or self.kd:
            kw.update(ki=self.ki, kd=self.kd)
        return kw


@dataclasses.dataclass(frozen=True)
class EvalConfig(RunFlags):
    """Flags of `fbfm eval`: paired closed-loop episodes of each method on the shipped checkpoints.

    The defaults are a short first run (one task, the joint model, 30 episodes); the full grid is
    `fbfm eval --tasks push ball_stop push_sequence --archs joint stagewise --methods sync none rtc rtc_exp
    bid fbfm --episodes 1000 --batch 500 --name full`."""

    tasks: tuple[Task, ...] = DEFAULT_TASKS
    """tasks to evaluate, one or more (the tasks with an agent)"""
    archs: tuple[Arch, ...] = ("joint",)
    """model architectures, one or more: joint (one flow over states and actions) or stagewise"""
    methods: tuple[Method, ...] = ("sync", "none", "rtc", "fbfm")
    """methods, one or more: sync (no delay), none (naive asynchronous), rtc (real-time chunking, committed
    prefix), rtc_exp (RTC's soft prefix), bid (bidirectional decoding), fbfm (feedback flow matching),
    fbfm_exp (FBFM with the soft prefix); on a model trained with --observe-max, rtc_told (RTC with the model
    told the delay's states are observed) and fbfm_untold (FBFM with it told none are); fbfm_own_context
    (stage-wise: FBFM's action flow on the state flow's own endpoint, no state-context refresh)"""
    episodes: int = 30
    """paired episodes per task, architecture and method: an integer in [1, 10^7]"""
    bid_samples: int = 8
    """native samples BID draws per chunk (it keeps the most coherent): an integer in [1, 1024]"""
    batch: int = 0
    """episodes per compiled call and stored chunk (0: all at once; sets the resume granularity): an
    integer in [0, 10^7]"""

    def __post_init__(self):
        super().__post_init__()
        flags.choice("tasks", self.tasks, Task.__args__)
        flags.choice("archs", self.archs, Arch.__args__)
        flags.choice("methods", self.methods, tuple(M.METHODS))
        if self.clock_stages != "both" and "stagewise" not in self.archs:
            raise flags.FlagError("clock_stages", "'both' unless --archs includes stagewise (the stage-wise "
                                  f"cells' option); --archs is {' '.join(self.archs)}", self.clock_stages)
        flags.numbers(self, {"episodes": (1, MAX_EPISODES, {"integer": True}),
                             "bid_samples": (1, 1024, {"integer": True}),
                             "batch": (0, MAX_EPISODES, {"integer": True})})

    def episode_runs(self) -> int:
        """Episode runs of the whole job: tasks x archs x methods x episodes."""
        return len(self.tasks) * len(self.archs) * len(self.methods) * self.episodes


def check_tasks(tasks, field: str = "tasks") -> None:
    """Closed-loop commands run tasks with an agent; the others are prediction-only scenes."""
    from sim import registry

    bad = [t for t in tasks if t not in registry.AGENT_TASKS]
    if bad or not tasks:
        scenes = ", ".join(t for t in registry.ALL if t not in registry.AGENT_TASKS)
        raise flags.FlagError(field, f"one or more of {', '.join(registry.AGENT_TASKS)}, the tasks with an agent "
                              f"(scenes without one, {scenes}, are for fbfm predict)", tuple(tasks))


def check_protocol(cell: wiring.Cell, protocols) -> None:
    """(delay, execution) pairs of the `--delay` (or swept delay values) and `--execution` flags against the
    cell's chunk length H; an execution of 0 stands for s = delay.

    The delay's actions execute while the next chunk is generated, so the execution
    horizon s must cover them and leave as many committed actions for the next
    chunk to inherit: delay <= s <= H - delay (RTC's protocol), hence delay <= H // 2.
    Checked before any result is stored, with the flags' names.
    """
    horizon = cell.ckpt.config.horizon
    where = f"the {horizon}-action chunks of {cell.task}/{cell.arch}"
    for delay, execution in protocols:
        if not 0 <= delay <= horizon // 2:
            raise flags.FlagError("delay", f"an integer in [0, {horizon // 2}] for {where} (s covers the delay and "
                                  "leaves as many committed actions to the next chunk)", delay)
        lo, hi = max(delay, 1), horizon - delay
        if execution and not lo <= execution <= hi:
            raise flags.FlagError("execution", f"0 (s = delay) or an integer in [max(delay, 1), H - delay] = "
                                  f"[{lo}, {hi}] for {where} with delay {delay}", execution)


def check_strides(cell: wiring.Cell, strides) -> None:
    """The rolling target's strides e in [0, H]: a window step past the chunk would never see a transition."""
    horizon = cell.ckpt.config.horizon
    for e in strides:
        if not 0 <= e <= horizon:
            raise flags.FlagError("encoder_stride", f"an integer in [0, {horizon}] for the {horizon}-action chunks "
                                  f"of {cell.task}/{cell.arch}", e)


def env_overrides(disturb: str) -> dict:
    """Task-config overrides of the `--disturb` flag."""
    if disturb == "default":
        return {}
    if disturb == "off":
        return {"disturb_prob": 0.0}
    out = {}
    allowed = "'default', 'off' or 'key=number,...' (task-config overrides)"
    for item in disturb.split(","):
        if "=" not in item:
            raise flags.FlagError("disturb", allowed, disturb)
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise flags.FlagError("disturb", allowed + f"; the value of {k.strip()!r} is no number", disturb) from None
        if not math.isfinite(out[k.strip()]):
            raise flags.FlagError("disturb", allowed + " with finite numbers", disturb)
    return out
