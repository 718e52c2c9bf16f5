"""Model configurations: frozen dataclasses, stored inside every checkpoint."""

from __future__ import annotations

import dataclasses

from models import condition_map

ARCHS = ("joint", "stagewise", "world")
# "step": one token per action and per state slot. "slot": one token per state slot holding the slot's state
# and the `state_stride` actions that lead to it (fewer, wider tokens: 10 instead of 34 for H = 24, which is
# what makes training on a 2-core CPU practical, and a state sits in the same token as its causes).
# "flat": the whole chunk, its history and its task in one vector, read by residual MLP blocks instead of
# attention (models.layers.MLPBackbone): two GEMMs per block, the CPU-trainable model (RTC's flow policies
# are MLP-based too); its time conditioning is `cond_width` wide.
TOKEN_LAYOUTS = ("step", "slot", "flat")


@dataclasses.dataclass(frozen=True)
class WAMConfig:
    """Shape and size of a world-action model.

    The chunk covers `horizon` actions and `horizon // state_stride` future state
    slots (slot i predicts z_{t + (i + 1) * state_stride}); the history holds
    `n_hist` real latents spaced `hist_stride` control steps apart, ending at z_t.
    """

    arch: str  # "joint" (DreamZero-like), "stagewise" (LingBot-VA-like) or "world" (states only)
    d_z: int  # latent size
    d_a: int  # action size (0 for "world")
    d_c: int  # task-condition size (0: no task token)
    horizon: int = 16
    state_stride: int = 4
    n_hist: int = 3
    hist_stride: int = 4
    width: int = 96
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    action_depth: int = 3  # stage-wise action network depth (the state network uses `depth`)
    dtype: str = "float32"  # compute dtype ("bfloat16" for the precision benchmark); params stay float32
    condition_map: str = "identity"  # how the task condition is read (models.condition_map)
    token_layout: str = "step"  # step | slot | flat (TOKEN_LAYOUTS)
    # > 0: the task input carries one more feature, o / observe_max, o the number of leading chunk steps whose
    # states the sampler observes while it runs (models.condition_map.with_observed); 0: the model does not read o
    observe_max: int = 0
    # flat layout: the state flow (stage-wise) or the joint flow also reads the measured slots, W Y and W per slot
    # (the feedback's target and slot weights, zero where nothing is measured): a learned state-feedback condition
    # beside FBFM's training-free guidance (models.objective.measured_slots trains it on the observed windows'
    # revealed slots)
    state_measured: bool = False

    def __post_init__(self):
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}; got {self.arch!r}")
        for name in ("d_z", "horizon", "state_stride", "n_hist", "hist_stride", "width", "depth", "heads",
                     "action_depth"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.d_a < (0 if self.arch == "world" else 1) or self.d_c < 0:
            raise ValueError(f"d_a must be >= 1 (0 for arch 'world') and d_c >= 0; got d_a={self.d_a}, d_c={self.d_c}")
        if self.arch == "world" and self.d_a != 0:
            raise ValueError(f"arch 'world' generates no actions: d_a must be 0; got {self.d_a}")
        if self.horizon % self.state_stride:
            raise ValueError(f"state_stride must divide horizon={self.horizon}; got {self.state_stride}")
        if self.width % self.heads:
            raise ValueError(f"heads must divide width={self.width}; got {self.heads}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"dtype must be 'float32' or 'bfloat16'; got {self.dtype!r}")
        condition_map.check(self.condition_map, self.d_z, self.d_c)
        if int(self.observe_max) < 0 or (self.observe_max and self.arch == "world"):
            raise ValueError(f"observe_max must be >= 0 (0 for arch 'world', which has no delay); "
                             f"got {self.observe_max}")
        if self.token_layout not in TOKEN_LAYOUTS:
            raise ValueError(f"token_layout must be one of {TOKEN_LAYOUTS}; got {self.token_layout!r}")
        if self.state_measured and (self.arch not in ("joint", "stagewise") or self.token_layout != "flat"):
            raise ValueError(f"state_measured needs arch 'joint' or 'stagewise' and token_layout 'flat'; got arch "
                             f"{self.arch!r}, token_layout {self.token_layout!r}")

    @property
    def cond_width(self) -> int:
        """Width of the flow-time vector that modulates the flat layout's MLP blocks."""
        return max(32, self.width // 4)

    @property
    def d_task(self) -> int:
        """Size of the task input the network reads: the condition, and o / observe_max if the model reads o."""
        return self.d_c + (1 if self.observe_max else 0)

    @property
    def n_slots(self) -> int:
        return self.horizon // self.state_stride

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> WAMConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown WAMConfig fields {sorted(unknown)}; valid: {sorted(names)}")
        return cls(**d)


# Larger networks for the GPU; the defaults above run on a 2-core CPU.
GPU_SCALE = dict(width=256, depth=6, heads=8, action_depth=4)
