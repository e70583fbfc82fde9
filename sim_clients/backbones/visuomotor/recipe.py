"""The visuomotor backbone's training recipe: `TrainConfig()` is the recipe the shipped network
(``docs/results/visuomotor-v10/checkpoint``) was trained with, and ``reguide-sim train-backbone
--backbone visuomotor`` takes its flags, defaults and help from these declarations. Kept free of
torch so that the command line starts without it."""

from __future__ import annotations

from dataclasses import dataclass

from proxy.options import option

from ...errors import SimInputError

NEUTRAL = {"tail_weight": 1.0, "dim_weights": None, "referent_weight": 0.0}
"""The loss without the recipe's weighting or auxiliary target: every step and column weigh 1."""


def floats(text: str) -> tuple[float, ...]:
    """``W,W,..`` as a tuple of numbers."""
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise SimInputError(f"{text!r}: wanted numbers separated by commas") from None


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """How the network is trained (`train.Trainer`); the fields with a flag are declared with it."""

    epochs: int = 10
    batch_size: int = option(64, help="visuomotor: batch size")
    lr: float = option(3e-4, help="visuomotor: peak learning rate (AdamW, cosine)")
    weight_decay: float = 1e-4
    shift: int = option(4, metavar="PX", unit="px",
                        help="visuomotor: random shift of the training images, up to PX pixels (0: none; trained "
                             "without it, the network fails more often)")
    jitter: float = 0.1          # brightness and contrast scaled by 1 +- this
    seed: int = 0
    device: str = option("cpu", help="visuomotor: torch device (cpu, cuda)")
    threads: int = 0             # torch intra-op threads (0: torch's default)
    executed: int = option(5, metavar="K",
                           help="visuomotor: leading steps of a chunk the client executes before it asks again "
                                "(the bench's replanning); they weigh 1 in the loss, the later ones --tail-weight")
    tail_weight: float = option(0.25, help="visuomotor: loss weight of a chunk's later steps")
    dim_weights: tuple[float, ...] | None = option(
        (1.0, 1.0, 1.0, 0.25, 0.25, 1.0, 1.0), metavar="W,..", parse=floats,
        help="visuomotor: loss weight of each action column (default: roll and pitch, the demonstrator's wrist "
             "wobble, at 0.25)")
    referent_weight: float = option(
        1.0, metavar="W",
        help="visuomotor: weight of the auxiliary, training-only target: where the object being worked on is "
             "relative to the hand, predicted from the cameras' features (0: none; `train.ReferentHead`)")
