"""The physical decoder networks (paper Sec. III-A) and the Miki-2022-style baseline.

One :class:`PhysicalDecoder` estimates one terrain parameter for the four feet; the twin is a
friction network and a stiffness network. Each has a proprioception-only path and a
proprioception + exteroception path (GRU -> temporal self-attention -> MLP head) whose
predictions a sigmoid gate mixes per foot. :class:`BeliefDecoderBaseline` is the single
recurrent path on the concatenated input that the paper compares against.

Inputs are raw observation windows (B, T, D) with a validity mask (B, T): front zero padding
marks missing history. Normalisation lives inside the module (running statistics saved with
the weights), so a checkpoint is everything the live service needs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from shared.torch_file import load_tensors


@dataclass(frozen=True)
class DecoderConfig:
    proprio_dim: int
    extero_dim: int
    outputs: int = 4
    history: int = 50
    hidden: int = 100
    gru_layers: int = 1
    head: tuple[int, ...] = (64, 32)  # hidden widths; the output layer (``outputs``) follows
    gate: tuple[int, ...] = (64, 64)
    attention_heads: int = 1
    leaky_slope: float = 0.01

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DecoderConfig:
        d = dict(d)
        d["head"], d["gate"] = tuple(d["head"]), tuple(d["gate"])
        return cls(**d)


class RunningNorm(nn.Module):
    """Per-feature running mean / std, merged batch by batch (Chan et al.) as data is ingested."""

    def __init__(self, dim: int, eps: float = 1e-4):
        super().__init__()
        self.eps = eps
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("m2", torch.zeros(dim, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, x.shape[-1]).double()
        n = x.shape[0]
        if n == 0:
            return
        batch_mean = x.mean(0)
        batch_m2 = ((x - batch_mean) ** 2).sum(0)
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += delta * n / total
        self.m2 += batch_m2 + delta**2 * self.count * n / total
        self.count.fill_(total)

    @property
    def std(self) -> torch.Tensor:
        # Before any data the normaliser is the identity, not a division by eps.
        if self.count < 2:
            return torch.ones_like(self.m2)
        return (self.m2 / self.count).sqrt().clamp(min=self.eps)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)

    def denormalize(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.std.to(y.dtype) + self.mean.to(y.dtype)


def mlp(inputs: int, widths: tuple[int, ...], outputs: int, slope: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for w in widths:
        layers += [nn.Linear(inputs, w), nn.LeakyReLU(slope)]
        inputs = w
    layers.append(nn.Linear(inputs, outputs))
    return nn.Sequential(*layers)


class RecurrentPath(nn.Module):
    """GRU over the window (hidden state zero at the window start), then optionally the last
    step attending over all valid steps; returns a (B, hidden) feature."""

    def __init__(self, inputs: int, cfg: DecoderConfig, attention: bool):
        super().__init__()
        self.gru = nn.GRU(inputs, cfg.hidden, num_layers=cfg.gru_layers, batch_first=True)
        self.attention = nn.MultiheadAttention(cfg.hidden, cfg.attention_heads, batch_first=True) if attention else None

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        states, _ = self.gru(x)
        last = states[:, -1:]
        if self.attention is None:
            return last[:, 0]
        # Only the current step's output is used, so attending with the last query alone is
        # the last row of full self-attention at a fraction of the cost.
        attended, _ = self.attention(last, states, states, key_padding_mask=~valid, need_weights=False)
        # Residual: attention adds to the GRU's state instead of replacing it (the paper gives no
        # more of the layer than "self-attention"; its heads and layers are settings).
        return (last + attended)[:, 0]


class _WindowModel(nn.Module):
    """Shared input handling: normalise, zero the padded steps (padding is zero in normalised
    space, i.e. an average observation), label statistics."""

    def __init__(self, cfg: DecoderConfig, label_dim: int):
        super().__init__()
        self.cfg = cfg
        self.proprio_norm = RunningNorm(cfg.proprio_dim)
        self.extero_norm = RunningNorm(cfg.extero_dim)
        self.label_norm = RunningNorm(label_dim)

    def update_statistics(self, proprio: torch.Tensor, extero: torch.Tensor, labels: torch.Tensor) -> None:
        # Each window's current step is a new sample; earlier steps were counted as their own
        # window's current step, so counting only the last row avoids weighting by overlap. That row
        # is never padding (windows are front-padded).
        self.proprio_norm.update(proprio[:, -1])
        self.extero_norm.update(extero[:, -1])
        self.label_norm.update(labels)

    def _inputs(self, proprio: torch.Tensor, extero: torch.Tensor, valid: torch.Tensor):
        keep = valid.unsqueeze(-1).to(proprio.dtype)
        return self.proprio_norm.normalize(proprio) * keep, self.extero_norm.normalize(extero) * keep


class PhysicalDecoder(_WindowModel):
    """One parameter (friction or stiffness) for 4 feet: two gated recurrent paths."""

    kind = "twin"

    def __init__(self, cfg: DecoderConfig):
        super().__init__(cfg, cfg.outputs)
        self.proprio_path = RecurrentPath(cfg.proprio_dim, cfg, attention=True)
        self.fused_path = RecurrentPath(cfg.proprio_dim + cfg.extero_dim, cfg, attention=True)
        self.proprio_head = mlp(cfg.hidden, cfg.head, cfg.outputs, cfg.leaky_slope)
        self.fused_head = mlp(cfg.hidden, cfg.head, cfg.outputs, cfg.leaky_slope)
        self.gate = mlp(2 * cfg.hidden, cfg.gate, cfg.outputs, cfg.leaky_slope)

    def forward(self, proprio: torch.Tensor, extero: torch.Tensor, valid: torch.Tensor) -> dict[str, torch.Tensor]:
        """Normalised prediction (B, outputs) and the gate: weight of the proprioception path."""
        p, g = self._inputs(proprio, extero, valid)
        f_p = self.proprio_path(p, valid)
        f_pg = self.fused_path(torch.cat((p, g), dim=-1), valid)
        gate = torch.sigmoid(self.gate(torch.cat((f_p, f_pg), dim=-1)))
        y = gate * self.proprio_head(f_p) + (1.0 - gate) * self.fused_head(f_pg)
        return {"normalized": y, "gate": gate}

    def predict(self, proprio, extero, valid) -> dict[str, torch.Tensor]:
        out = self(proprio, extero, valid)
        return {"value": self.label_norm.denormalize(out["normalized"]), "gate": out["gate"]}


class BeliefDecoderBaseline(_WindowModel):
    """Miki 2022-style belief decoder: one GRU on [o^p, o^g], an MLP head, both parameters
    (friction for 4 feet, then stiffness for 4 feet); no twin paths, no attention, no gate."""

    kind = "baseline"

    def __init__(self, cfg: DecoderConfig):
        super().__init__(cfg, cfg.outputs)
        self.path = RecurrentPath(cfg.proprio_dim + cfg.extero_dim, cfg, attention=False)
        self.head = mlp(cfg.hidden, cfg.head, cfg.outputs, cfg.leaky_slope)

    def forward(self, proprio, extero, valid) -> dict[str, torch.Tensor]:
        p, g = self._inputs(proprio, extero, valid)
        return {"normalized": self.head(self.path(torch.cat((p, g), dim=-1), valid))}

    def predict(self, proprio, extero, valid) -> dict[str, torch.Tensor]:
        return {"value": self.label_norm.denormalize(self(proprio, extero, valid)["normalized"])}


MODEL_CLASSES = {cls.kind: cls for cls in (PhysicalDecoder, BeliefDecoderBaseline)}


@dataclass
class Checkpoint:
    """What a decoder checkpoint file holds (model part only; training state is separate)."""

    name: str  # "friction", "stiffness" or "baseline"
    kind: str
    config: DecoderConfig
    state: dict
    card: dict = field(default_factory=dict)
    # (N, 2) offsets of the height samples it was trained on; None: not recorded (older checkpoints).
    height_pattern: list[list[float]] | None = None

    def build(self) -> _WindowModel:
        """The model; ValueError for an unknown kind or weights that do not fit its config."""
        if self.kind not in MODEL_CLASSES:
            raise ValueError(f"{self.name}: unknown decoder kind {self.kind!r} (known: {', '.join(MODEL_CLASSES)})")
        model = MODEL_CLASSES[self.kind](self.config)
        try:
            model.load_state_dict(self.state)
        except RuntimeError as exc:  # missing, unexpected or misshapen tensors
            raise ValueError(f"{self.name}: weights do not fit its {self.kind} config: {exc}") from None
        return model.eval()

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "kind": self.kind,
            "config": self.config.to_dict(),
            "state": self.state,
            "card": self.card,
            "height_pattern": self.height_pattern,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Checkpoint:
        config = DecoderConfig.from_dict(d["config"])
        return cls(d["name"], d["kind"], config, d["state"], d.get("card", {}), d.get("height_pattern"))

    def save(self, path) -> None:
        torch.save(self.to_dict(), path)

    @classmethod
    def load(cls, path) -> Checkpoint:
        """The checkpoint at `path`; FileNotFoundError if there is none, ValueError if it is not one."""
        saved = load_tensors(path, f"{path}: not a ptp decoder checkpoint")
        try:
            return cls.from_dict(saved)
        except Exception as exc:  # a torch file of other contents: missing keys, other types
            raise ValueError(f"{path}: not a ptp decoder checkpoint ({type(exc).__name__}: {exc})") from None
