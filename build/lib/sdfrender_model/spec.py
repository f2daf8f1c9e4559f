"""Experiment specs: what network to build and how to train it, read from JSON.

A spec file holds ``{"network": {...}, "training": {...}}``; every key is
checked, and an unknown key or an invalid value is an error that names the
key and the allowed values. Missing keys take DeepSDF's defaults.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

ATTENTION_FORMS = ("none", "self", "cross_coords", "cross_latent", "single_token")
PAPER_ATTENTION_FORMS = ("paper_self", "paper_cross_coords", "paper_cross_latent")  # model.paper_attention
ENCODING_ORDERS = ("by_coordinate", "by_frequency")
MAX_WIDTH, MAX_LAYERS = 8192, 64  # far beyond the paper's networks; guards against a typo's out-of-memory crash
MAX_FREQUENCIES = 30  # 2^30 pi: beyond, float32 coordinates carry no phase at all


class SpecError(ValueError):
    """A spec that cannot be used, with a one-line reason naming the key."""


@dataclass(frozen=True)
class NetworkSpec:
    """The AttentionSDF family: DeepSDF plus three switchable changes.

    ``layer_norm``, ``xyz_in_all`` and ``extra_tanh`` are DeepSDF decoder options that sdfrender's own
    specs leave off and imported experiments may use (``norm_layers`` without weight norm,
    ``xyz_in_all``, ``use_tanh``); ``encoding_order`` and the ``paper_*`` attention forms (with
    ``attention_blocks``) describe networks of the AttentionSDF paper's code."""

    latent_size: int = 256
    hidden: tuple[int, ...] = (512,) * 8
    latent_in: tuple[int, ...] = (4,)
    dropout: float = 0.2
    weight_norm: bool = True
    layer_norm: tuple[int, ...] = ()  # hidden layers whose output is layer-normalized before the ReLU
    xyz_in_all: bool = False  # the point (the decoder input's last features) joins every layer's input after the first
    extra_tanh: bool = False  # a second tanh on the output (DeepSDF's use_tanh; its output always has one)
    positional_frequencies: int = 0
    encoding_order: str = "by_coordinate"  # the encoded features' order: each coordinate's frequencies, or each frequency's coordinates
    attention: str = "none"
    attention_tokens: int = 8
    attention_width: int = 128
    attention_heads: int = 4
    attention_blocks: int = 1  # transformer blocks of the paper_* forms
    local_codes: bool = False
    local_hidden: int = 64

    def validate(self) -> None:
        _require(0 < self.latent_size <= MAX_WIDTH, "network.latent_size", f"a positive integer up to {MAX_WIDTH}")
        _require(0 < len(self.hidden) <= MAX_LAYERS and all(0 < h <= MAX_WIDTH for h in self.hidden), "network.hidden",
                 f"a list of 1 to {MAX_LAYERS} widths, each in 1..{MAX_WIDTH}")
        _require(all(0 < i < len(self.hidden) for i in self.latent_in), "network.latent_in", f"layer indices in 1..{len(self.hidden) - 1}")
        _require(0 <= self.dropout < 1, "network.dropout", "a probability in [0, 1)")
        _require(0 <= self.positional_frequencies <= MAX_FREQUENCIES, "network.positional_frequencies",
                 f"0 (off) or a count up to {MAX_FREQUENCIES}")
        _require(all(0 <= i < len(self.hidden) for i in self.layer_norm), "network.layer_norm",
                 f"hidden layer indices in 0..{len(self.hidden) - 1}")
        _require(self.encoding_order in ENCODING_ORDERS, "network.encoding_order", "one of " + ", ".join(ENCODING_ORDERS))
        forms = ATTENTION_FORMS + PAPER_ATTENTION_FORMS
        _require(self.attention in forms, "network.attention", "one of " + ", ".join(forms))
        _require(0 < self.attention_blocks <= MAX_LAYERS, "network.attention_blocks", f"a positive integer up to {MAX_LAYERS}")
        _require(self.attention_tokens > 0, "network.attention_tokens", "a positive integer")
        _require(0 < self.attention_width <= MAX_WIDTH, "network.attention_width", f"a positive integer up to {MAX_WIDTH}")
        _require(self.attention_heads > 0, "network.attention_heads", "a positive integer")
        _require(0 < self.local_hidden <= MAX_WIDTH, "network.local_hidden", f"a positive integer up to {MAX_WIDTH}")
        if self.attention in ATTENTION_FORMS[1:]:
            _require(self.latent_size % self.attention_tokens == 0,
                     "network.attention_tokens", f"a divisor of latent_size ({self.latent_size})")
        if self.attention != "none":
            _require(self.attention_width % self.attention_heads == 0, "network.attention_heads", "a divisor of attention_width")


@dataclass(frozen=True)
class TrainingSpec:
    """DeepSDF's auto-decoder recipe."""

    epochs: int = 2000
    scenes_per_batch: int = 64
    samples_per_scene: int = 16384
    clamp_distance: float = 0.1
    code_init_std: float = 0.0  # 0 means 1 / sqrt(latent_size), DeepSDF's choice
    code_max_norm: float = 1.0  # codes are scaled back to this length at each lookup; 0: no bound
    code_regularization: float = 1e-4
    code_regularization_ramp_epochs: int = 100
    network_lr: float = 5e-4
    codes_lr: float = 1e-3
    lr_step_epochs: int = 500
    lr_step_factor: float = 0.5
    checkpoint_every: int = 100
    seed: int = 0

    def validate(self) -> None:
        for name in ("epochs", "scenes_per_batch", "samples_per_scene", "lr_step_epochs", "checkpoint_every"):
            _require(getattr(self, name) > 0, f"training.{name}", "a positive integer")
        _require(self.samples_per_scene % 2 == 0, "training.samples_per_scene", "an even number (half positive, half negative)")
        for name in ("clamp_distance", "network_lr", "codes_lr"):
            _require(getattr(self, name) > 0, f"training.{name}", "a positive number")
        _require(self.code_max_norm >= 0, "training.code_max_norm", "a positive number, or 0 for codes without a bound")
        _require(0 < self.lr_step_factor <= 1, "training.lr_step_factor", "a number in (0, 1] (each step multiplies the rates by it)")
        _require(self.code_regularization >= 0, "training.code_regularization", "a non-negative number")
        _require(self.code_init_std >= 0, "training.code_init_std", "0 (DeepSDF's 1 / sqrt(latent_size)) or a positive number")
        _require(self.code_regularization_ramp_epochs >= 0, "training.code_regularization_ramp_epochs",
                 "0 (no ramp) or a positive number of epochs")
        _require(self.seed >= 0, "training.seed", "a non-negative integer")


@dataclass(frozen=True)
class ExperimentSpec:
    network: NetworkSpec = field(default_factory=NetworkSpec)
    training: TrainingSpec = field(default_factory=TrainingSpec)

    def to_dict(self) -> dict:
        """Plain JSON types (lists, not tuples), as saved in spec.json and checkpoints."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


def spec_from_dict(document: dict, source: str = "spec") -> ExperimentSpec:
    """Build and validate a spec; unknown sections or keys are errors."""
    if not isinstance(document, dict):
        raise SpecError(f"{source}: expected a JSON object with 'network' and 'training'")
    sections = {"network": NetworkSpec, "training": TrainingSpec}
    unknown = set(document) - set(sections)
    if unknown:
        raise SpecError(f"{source}: unknown section {sorted(unknown)[0]!r}; allowed: network, training")
    built = {name: _build(kind, document.get(name, {}), f"{source}: {name}") for name, kind in sections.items()}
    spec = ExperimentSpec(**built)
    try:
        spec.network.validate()
        spec.training.validate()
    except SpecError as error:
        raise SpecError(f"{source}: {error}") from None
    return spec


def load_spec(path: Path | str) -> ExperimentSpec:
    path = Path(path)
    try:
        document = json.loads(path.read_text())
    except FileNotFoundError:
        raise SpecError(f"{path}: no such spec file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise SpecError(f"{path}: not valid JSON ({error})") from None
    except OSError as error:
        raise SpecError(f"{path}: cannot read the spec ({error.strerror or error})") from None
    return spec_from_dict(document, str(path))


def _build(kind, values: dict, where: str):
    if not isinstance(values, dict):
        raise SpecError(f"{where}: expected an object")
    hints = typing.get_type_hints(kind)
    allowed = [f.name for f in dataclasses.fields(kind)]
    converted = {}
    for key, value in values.items():
        if key not in allowed:
            raise SpecError(f"{where}: unknown key {key!r}; allowed: {', '.join(allowed)}")
        converted[key] = _convert(value, hints[key], f"{where}.{key}")
    return kind(**converted)


def _convert(value, kind, where: str):
    if typing.get_origin(kind) is tuple:
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise SpecError(f"{where}: expected a list of integers, got {value!r}")
        return tuple(value)
    if kind is bool:
        if not isinstance(value, bool):
            raise SpecError(f"{where}: expected true or false, got {value!r}")
        return value
    if kind is int and (not isinstance(value, int) or isinstance(value, bool)):
        raise SpecError(f"{where}: expected an integer, got {value!r}")
    if kind is float and (not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value)):
        raise SpecError(f"{where}: expected a finite number, got {value!r}")
    if kind is str and not isinstance(value, str):
        raise SpecError(f"{where}: expected a string, got {value!r}")
    return float(value) if kind is float else value


def _require(condition: bool, key: str, allowed: str) -> None:
    if not condition:
        raise SpecError(f"invalid {key}: must be {allowed}")


SHIPPED_SPECS = Path(__file__).parent / "specs"


def shipped_spec_names() -> list[str]:
    return sorted(path.stem for path in SHIPPED_SPECS.glob("*.json"))


def resolve_spec(name_or_path: str) -> ExperimentSpec:
    """A spec file's path, or the name of a shipped spec (``deepsdf``, ``deepsdf-cpu``, ...)."""
    path = Path(name_or_path)
    if path.is_file():
        return load_spec(path)
    if (SHIPPED_SPECS / f"{name_or_path}.json").is_file():
        return load_spec(SHIPPED_SPECS / f"{name_or_path}.json")
    raise SpecError(f"{name_or_path}: no such spec file or shipped spec; shipped: {', '.join(shipped_spec_names())}")
