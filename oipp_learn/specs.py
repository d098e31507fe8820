"""The learned models by name: each one's architecture, without torch.

:data:`MODEL_SPECS` names the networks of :mod:`oipp_learn.models`; :data:`LEARNED_MODELS` adds
the fusion predictor of :mod:`oipp_learn.fusion`, and :data:`ALIASES` the names that stand for
another one. The command line and the predictor registry take their names from here, so that
they need not import torch to know them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

ENCODERS = ("fc", "lstm", "transformer")
HEADS = ("nae", "oipp-nae", "dpe", "residual")


@dataclass(frozen=True)
class ModelSpec:
    """Architecture of one learned predictor."""

    name: str
    """Model name, e.g. ``"oipp-nae"``."""
    encoder: str
    """Encoder E: ``"fc"``, ``"lstm"`` or ``"transformer"``."""
    head: str
    """Predictor type: ``"nae"`` (Yu et al.), ``"oipp-nae"``, ``"dpe"`` or ``"residual"``."""
    hidden: int = 128
    """Width of every hidden layer, units."""
    core_layers: int = 2
    """Layers of the core LSTM."""
    tf_layers: int = 1
    """Transformer encoder layers (``transformer`` encoder only)."""
    tf_heads: int = 4
    """Attention heads (``transformer`` encoder only)."""
    tf_ff: int = 256
    """Feed-forward width of the Transformer layers, units."""

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"unknown encoder {self.encoder!r}; known: {ENCODERS}")
        if self.head not in HEADS:
            raise ValueError(f"unknown head {self.head!r}; known: {HEADS}")

    @property
    def kind(self) -> str:
        """``"rollout"`` (impact from a predicted path) or ``"direct"`` (DPE-type)."""
        return "direct" if self.head == "dpe" else "rollout"

    def to_dict(self) -> dict:
        """Plain dict for a checkpoint."""
        return asdict(self)


MODEL_SPECS: dict[str, ModelSpec] = {
    "nae": ModelSpec("nae", "fc", "nae"),
    "dpe": ModelSpec("dpe", "fc", "dpe"),
    "oipp-nae": ModelSpec("oipp-nae", "lstm", "oipp-nae"),
    "oipp-dpe": ModelSpec("oipp-dpe", "lstm", "dpe"),
    "oipp-nae-fc": ModelSpec("oipp-nae-fc", "fc", "oipp-nae"),
    "oipp-nae-tr": ModelSpec("oipp-nae-tr", "transformer", "oipp-nae"),
    "residual": ModelSpec("residual", "lstm", "residual"),
}
"""The seven shipped models by name."""


FUSION_MODEL = "oipp-fusion"
"""The fusion of a DPE network with the physics rollout (:mod:`oipp_learn.fusion`)."""

LEARNED_MODELS = (*MODEL_SPECS, FUSION_MODEL)
"""Every learned model a checkpoint can hold (what ``oipp train --model`` trains)."""

ALIASES = {"recommended": FUSION_MODEL}
"""Model names that stand for another one: ``recommended`` is the predictor recommended for unseen objects."""
