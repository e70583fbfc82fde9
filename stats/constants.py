"""The declared constants of the paper's statistics table, its quantile levels, and the rules
that mining and the run time share.

`MiningConfig` is everything ReGuide takes as given rather than measured: the quantile levels of
Sec. 3.1 and the declared constants of App. A.7, each named with its symbol and unit. Mining
writes it into the statistics file (``config``) and the run time reads it back from there, so a
statistics file carries the exact constants it was mined with and the proxy uses no other.

The S7 no-progress rule (`Progress`) and the gripper's rest band (`GRIPPER_REST`) are defined
here once, for the miner that measures the window N and the engine that applies it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import embedding
from .errors import StatsValueError


@dataclass(frozen=True, kw_only=True)
class MiningConfig:
    """Quantile levels (Sec. 3.1) and declared constants (App. A.7). Symbols as in the paper."""

    target: float = 0.5          # Q_.5: targets (medians)
    upper: float = 0.95          # Q_.95: bounds and tolerances (s, s_R, tau_R, r_e, Omega_d)
    lower: float = 0.05          # Q_.05: the lower height envelope (underline m_f)
    trigger: float = 0.25        # Q_.25: commitment radii rho_e and carry radii
    envelope: float = 1.0        # G12: the quantile of the commanded actions that bounds the policy's (1: their range)
    n_consecutive: int = 3       # n: consecutive replans for a heading verdict, a stalled transport, a certificate
    epsilon: float = 0.004       # epsilon [m]: below this an offset counts as zero; also the progress of a release
    bin_width: float = 0.02      # width of the distance bins of the height profiles [m]
    min_bin_samples: int = 20    # samples a profile bin needs to count
    min_class_demos: int = 10    # demonstrations a destination class needs for a profile
    engagement_window: int = 8   # frames of co-motion that make an engagement
    onset_height: float = 0.03   # [m] above rest: the effect onset, and the lift that makes an object held (P3)
    transports_per_stage: int = 2   # the transport budget of a stage (G10)
    no_progress_steps: int = 40     # N [steps] where no approach demonstration measures it
    no_progress_steps_after_clause: int = 75  # N [steps] for an instance issued after a completed clause
    pos_scale: float = 0.05      # sigma_p [m per action unit]
    rot_scale: float = 0.5       # sigma_R [rad per action unit]
    actions: str = "delta"       # "delta": LIBERO-style delta commands; "pose": absolute targets (abs-eef, joint)
    mask_band: tuple[float, float] = (0.04, 0.12)  # distances [m] over which a side-approached class is told (G7)
    fixed_height: float = 0.25   # [m] the fixed hover of the ablations A1 and A4 over their referent
    hover_radius: float = 0.02   # [m] a push's hover: the TCP's height while within this of the pre-contact point
    lateral: str = "min"   # V1: r_e as the min (paper) or the max of the closing scatter and the half-extent
    scene_encoder: str = embedding.DEFAULT  # S1: the first-frame embedding ("onnx:PATH" for a pretrained model)

    def __post_init__(self) -> None:
        for name in ("target", "upper", "lower", "trigger", "envelope"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise StatsValueError(f"quantile level {name}={getattr(self, name)} is outside [0, 1]")
        if self.epsilon <= 0 or self.bin_width <= 0:
            raise StatsValueError("epsilon and bin_width must be positive")
        if self.actions not in ("delta", "pose"):
            raise StatsValueError(f"actions={self.actions!r}: choose 'delta' or 'pose'")
        if self.lateral not in ("min", "max"):
            raise StatsValueError(f"lateral={self.lateral!r}: choose 'min' or 'max'")
        try:
            embedding.encoder(self.scene_encoder)  # fails here, naming the problem, before any mining
        except ValueError as exc:
            raise StatsValueError(f"scene_encoder: {exc}") from None


GRIPPER_REST = 0.002
"""[m] A change of the finger opening below this is the gripper at rest: the S5 grasp gate
needs it between observations, and S7 counts a closing beyond it as progress (the fingers'
settling jitter in the simulator stays under 1 mm)."""


@dataclass
class Progress:
    """S7: steps since the last step of progress on any of three channels: the position
    residual to the grasp configuration falling by more than `pos_unit` (s), the posture
    residual by more than `rot_unit` (s_R), the gripper closing by more than `GRIPPER_REST`.
    The miner runs it over the approach segments of the demonstrations to measure the longest
    run (N is one more), the engine over the live episode; both pass the same units."""

    pos_unit: float
    rot_unit: float
    best_pos: float = math.inf
    best_rot: float = math.inf
    best_grip: float = math.inf
    since_step: int | None = None

    def update(self, step: int, pos_res: float, rot_res: float, grip: float) -> int:
        """Feed the residuals [m, rad] and the finger opening [m] at control step `step`;
        returns the steps since the last progress."""
        progress = (
            pos_res < self.best_pos - self.pos_unit
            or rot_res < self.best_rot - self.rot_unit
            or grip < self.best_grip - GRIPPER_REST
        )
        self.best_pos, self.best_rot = min(self.best_pos, pos_res), min(self.best_rot, rot_res)
        self.best_grip = min(self.best_grip, grip)
        if progress or self.since_step is None:
            self.since_step = step
        return step - self.since_step

    def touch(self, step: int) -> None:
        """Contact with the instructed object: the counter does not run meanwhile."""
        self.since_step = step
