"""The simulated critic's noise model and its named presets.

A simulated answer is the domain's privileged value passed through, in this order:
confusion (answer about a similarly named object instead), systematic bias, gaussian noise,
clipping to [0, 1], quantisation, and finally, with probability ``invalid_rate``, replacement of
the whole answer by non-numeric text (which the ordinary parser then rejects).

Every random draw for an item comes from a generator seeded by sha256(seed, preset, prompt), so a
value depends only on the seed and the item's canonical prompt: not on the batch it arrived in,
its position, the batch size, or whether the cache was warm.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass

import numpy as np

INVALID_ANSWERS = (
    "I cannot determine the value from this description.",
    "high",
    "N/A",
    "The robot should move closer to the goal first.",
    "unknown",
)


@dataclass(frozen=True)
class NoiseModel:
    sigma: float = 0.0  # std of additive gaussian noise, in value units
    bias: float = 0.0  # systematic offset added before clipping
    quant_step: float = 0.0  # answers rounded to multiples of this (0: no rounding beyond 3 decimals)
    invalid_rate: float = 0.0  # probability of a non-numeric answer
    confusion_rate: float = 0.0  # probability of answering about a confusable variant

    def __post_init__(self) -> None:
        for name in ("sigma", "quant_step"):
            if getattr(self, name) < 0 or not math.isfinite(getattr(self, name)):
                raise ValueError(f"noise {name} must be finite and >= 0, got {getattr(self, name)}")
        if not math.isfinite(self.bias):
            raise ValueError(f"noise bias must be finite, got {self.bias}")
        for name in ("invalid_rate", "confusion_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"noise {name} must be in [0, 1], got {getattr(self, name)}")

    def describe(self) -> str:
        return ",".join(f"{f.name}={getattr(self, f.name):g}" for f in dataclasses.fields(self))


PRESETS: dict[str, NoiseModel] = {
    # A calibrated critic that answers in two decimals: only the rounding departs from the truth.
    "sim-clean": NoiseModel(sigma=0.0, bias=0.0, quant_step=0.01, invalid_rate=0.0, confusion_rate=0.0),
    # The default for experiments: noisy, coarse, occasionally unparseable or confused.
    "sim-noisy": NoiseModel(sigma=0.10, bias=0.0, quant_step=0.05, invalid_rate=0.02, confusion_rate=0.05),
    # A weak critic: large noise, optimistic bias, often confused or unparseable.
    "sim-poor": NoiseModel(sigma=0.25, bias=0.10, quant_step=0.1, invalid_rate=0.10, confusion_rate=0.20),
}
NOISE_FIELDS = tuple(f.name for f in dataclasses.fields(NoiseModel))


def item_rng(seed: int, salt: str, prompt: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{int(seed)}\x00{salt}\x00{prompt}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:16], "little"))


@dataclass(frozen=True)
class NoisyDraw:
    """The random part of one simulated answer, drawn in a fixed order."""

    confused: bool
    variant_u: float  # picks which confusable variant, if confused
    gaussian: float  # standard normal
    invalid: bool
    invalid_choice: int


def draw(noise: NoiseModel, rng: np.random.Generator) -> NoisyDraw:
    u_confuse, u_variant, u_invalid, u_text = rng.random(4)
    return NoisyDraw(
        confused=bool(u_confuse < noise.confusion_rate),
        variant_u=float(u_variant),
        gaussian=float(rng.standard_normal()),
        invalid=bool(u_invalid < noise.invalid_rate),
        invalid_choice=int(u_text * len(INVALID_ANSWERS)),
    )


def answer_decimals(quant_step: float) -> int:
    """Decimals an answer is written with: enough to write every multiple of ``quant_step`` exactly
    (0.025 needs 3, so a step of 0.025 is not undone by writing 0.125 as "0.12"), at least 2, and
    3 without quantisation; at most 6."""
    if quant_step <= 0:
        return 3
    for d in range(2, 7):
        scaled = quant_step * 10**d
        if abs(scaled - round(scaled)) < 1e-9 * max(1.0, scaled):
            return d
    return 6


def noisy_value(noise: NoiseModel, base_value: float, d: NoisyDraw) -> float:
    v = float(base_value) + noise.bias + noise.sigma * d.gaussian
    v = min(1.0, max(0.0, v))
    if noise.quant_step > 0:
        v = round(v / noise.quant_step) * noise.quant_step
        v = min(1.0, max(0.0, v))
    return round(v, max(3, answer_decimals(noise.quant_step)))


def format_answer(noise: NoiseModel, value: float, d: NoisyDraw) -> str:
    """The text a simulated critic "says" for one item."""
    if d.invalid:
        return INVALID_ANSWERS[d.invalid_choice]
    return f"{value:.{answer_decimals(noise.quant_step)}f}"
