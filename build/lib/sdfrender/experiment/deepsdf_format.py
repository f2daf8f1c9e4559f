"""DeepSDF's experiment folders, as facebookresearch/DeepSDF and the AttentionSDF paper's code write them.

::

    SRC/specs.json                                   NetworkArch, NetworkSpecs, CodeLength, TrainSplit, TestSplit, ...
    SRC/<TrainSplit>, SRC/<TestSplit>                split files, {"<dataset>": {"<class>": ["<id>", ...]}}
    SRC/ModelParameters/<latest|EPOCH>.pth           {"epoch", "model_state_dict"} (DataParallel's "module." prefix or not)
    SRC/LatentCodes/<latest|EPOCH>.pth               {"epoch", "latent_codes": {"weight": (N, L)}}, or (N, 1, L)
    SRC/Reconstructions/<epoch>/Codes/<dataset>/<class>/<id>.pth   a fitted code, (1, 1, L) or (1, L)
    SRC/Reconstructions/<epoch>/Meshes/<dataset>/<class>/<id>.ply  its mesh

This module owns the translation both ways: ``specs.json`` <-> :class:`~sdfrender_model.spec.NetworkSpec`
and the peers' tensor names <-> sdfrender's. Code rows follow the split file's enumeration (datasets,
then classes, then ids, in file order), as DeepSDF's data loader reads them.

The two architectures:

- ``deep_sdf_decoder``: DeepSDF's ``Decoder``. Weight norm on every hidden layer is kept as weight norm;
  on some layers only (or on the output layer) it is folded into plain weights, the same function.
  ``norm_layers`` without weight norm are layer norms; ``use_tanh`` is a second tanh on the output.
  Dropout and latent dropout act in training only; dropout is kept where it covers every hidden layer.
- ``models``: the paper code's ``Attention_SDF`` (:mod:`sdfrender_model.paper_attention`). Its positional
  encoding min/max-normalizes coordinates over each batch, so a point's SDF depends on its batch; the
  import fixes the bounds to [-1, 1]^3, the cube that holds every unit-sphere point (the encoding reads
  the coordinates as they are). ``pre_norm`` (points projected onto the unit sphere) is refused.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

from sdfrender_model.spec import NetworkSpec, SpecError, TrainingSpec

ARCHITECTURES = ("deep_sdf_decoder", "models")
DECODER_KEYS = ("dims", "dropout", "dropout_prob", "norm_layers", "latent_in", "weight_norm", "xyz_in_all", "use_tanh",
                "latent_dropout")
PAPER_KEYS = ("decoder_dims", "cross_atten_num", "self_attn", "if_pos_emb", "if_coord_query", "pre_norm", "pos_emb_freq",
              *DECODER_KEYS[1:])
PAPER_HEADS, PAPER_HEAD_WIDTH, PAPER_FREQUENCIES = 8, 64, 5  # the paper code's Transformer and Attention_SDF defaults
DATA_PARALLEL_PREFIX = "module."


class PeerFormatError(ValueError):
    """A DeepSDF-style folder that cannot be imported or written, with a one-line reason naming the file."""


@dataclass
class PeerNetwork:
    """A peer network as sdfrender builds it, and how its tensors are renamed."""

    spec: NetworkSpec
    folded_layers: list[int] = field(default_factory=list)  # peer weight-norm layers held as plain weights
    notes: list[str] = field(default_factory=list)  # what the import changed or dropped, for import.json and the report


def read_specs(folder: Path) -> dict:
    path = Path(folder) / "specs.json"
    try:
        specs = json.loads(path.read_text())
    except FileNotFoundError:
        raise PeerFormatError(f"{folder}: no specs.json; not a DeepSDF-style experiment folder") from None
    except (OSError, ValueError) as error:
        raise PeerFormatError(f"{path}: not readable JSON ({error})") from None
    if not isinstance(specs, dict):
        raise PeerFormatError(f"{path}: expected a JSON object")
    for key in ("NetworkArch", "NetworkSpecs", "CodeLength"):
        if key not in specs:
            raise PeerFormatError(f"{path}: no {key}")
    if specs["NetworkArch"] not in ARCHITECTURES:
        raise PeerFormatError(f"{path}: NetworkArch {specs['NetworkArch']!r} is not importable; known: {', '.join(ARCHITECTURES)}")
    return specs


def peer_network(specs: dict, where: Path) -> PeerNetwork:
    """The sdfrender network of a peer's ``specs.json``; a spec it cannot express is a :class:`PeerFormatError`."""
    arch, network = specs["NetworkArch"], specs["NetworkSpecs"]
    if not isinstance(network, dict):
        raise PeerFormatError(f"{where}: NetworkSpecs is not an object")
    allowed = DECODER_KEYS if arch == "deep_sdf_decoder" else PAPER_KEYS
    unknown = sorted(set(network) - set(allowed))
    if unknown:
        raise PeerFormatError(f"{where}: NetworkSpecs key {unknown[0]!r} is not one of {arch}'s: {', '.join(allowed)}")
    hidden = network.get("dims" if arch == "deep_sdf_decoder" else "decoder_dims")
    if not _integers(hidden) or not hidden:
        raise PeerFormatError(f"{where}: NetworkSpecs.{'dims' if arch == 'deep_sdf_decoder' else 'decoder_dims'} must be a list of widths")
    result = PeerNetwork(NetworkSpec())
    norm_layers = _index_list(network, "norm_layers", where)
    dropout_layers = network.get("dropout")
    dropout_layers = [] if dropout_layers is None else _index_list(network, "dropout", where)
    weight_norm = _flag(network, "weight_norm", arch == "models", where)
    all_hidden = set(range(len(hidden)))
    keep_weight_norm = weight_norm and set(norm_layers) == all_hidden
    if weight_norm and not keep_weight_norm:
        result.folded_layers = sorted(norm_layers)
        result.notes.append(f"weight norm of layers {result.folded_layers} folded into plain weights (the same function)")
    if not weight_norm and len(hidden) in norm_layers:
        result.notes.append("the output layer's layer norm is dropped: DeepSDF's Decoder creates it but never applies it")
    probability = float(network.get("dropout_prob", 0.0))
    dropout = probability if set(dropout_layers) == all_hidden and probability > 0 else 0.0
    if dropout_layers and not dropout:
        result.notes.append(f"dropout on layers {dropout_layers} only is not kept (it acts in training alone)")
    if _flag(network, "latent_dropout", False, where):
        result.notes.append("latent dropout is not kept (it acts in training alone)")
    options = dict(
        latent_size=_positive(specs, "CodeLength", where), hidden=tuple(hidden),
        latent_in=tuple(_index_list(network, "latent_in", where)), dropout=dropout, weight_norm=keep_weight_norm,
        layer_norm=tuple(sorted(i for i in norm_layers if i < len(hidden))) if not weight_norm else (),
        xyz_in_all=_flag(network, "xyz_in_all", False, where), extra_tanh=_flag(network, "use_tanh", False, where),
    )
    if arch == "models":
        if _flag(network, "pre_norm", False, where):
            raise PeerFormatError(f"{where}: NetworkSpecs.pre_norm (every point projected onto the unit sphere) is not supported")
        self_attention, coordinate_query = _flag(network, "self_attn", None, where), _flag(network, "if_coord_query", True, where)
        positional = _flag(network, "if_pos_emb", True, where)
        frequencies = int(network.get("pos_emb_freq", PAPER_FREQUENCIES)) if positional else 0
        options.update(
            attention="paper_self" if self_attention else "paper_cross_coords" if coordinate_query else "paper_cross_latent",
            attention_blocks=_positive(network, "cross_atten_num", where), attention_heads=PAPER_HEADS,
            attention_width=PAPER_HEADS * PAPER_HEAD_WIDTH, positional_frequencies=frequencies, encoding_order="by_frequency",
        )
        if positional:
            result.notes.append("positional encoding bounds fixed to [-1, 1]^3 (the paper code normalizes coordinates "
                                "per batch, so its SDF of a point depends on its batch)")
        if not self_attention:
            result.notes.append("cross attention: the feed-forward layers' context norms are kept unused (the paper "
                                "code's forward pass reads a context it is never given there)")
    try:
        result.spec = NetworkSpec(**options)
        result.spec.validate()
    except SpecError as error:
        raise PeerFormatError(f"{where}: {error}") from None
    return result


def peer_training(specs: dict, where: Path) -> TrainingSpec:
    """The training settings of ``specs.json`` that sdfrender's fitting and records use. Codes are used as
    stored: DeepSDF bounds them (CodeBound) at each lookup in training, and its own evaluation and
    reconstruction read them unbounded, so the import keeps no bound (code_max_norm 0)."""
    try:
        training = TrainingSpec(
            epochs=int(specs.get("NumEpochs", TrainingSpec.epochs)),
            scenes_per_batch=int(specs.get("ScenesPerBatch", TrainingSpec.scenes_per_batch)),
            samples_per_scene=int(specs.get("SamplesPerScene", TrainingSpec.samples_per_scene)),
            clamp_distance=float(specs.get("ClampingDistance", TrainingSpec.clamp_distance)),
            code_regularization=float(specs.get("CodeRegularizationLambda", TrainingSpec.code_regularization))
            if specs.get("CodeRegularization", True) else 0.0,
            code_max_norm=0.0,
        )
        training.validate()
    except (SpecError, TypeError, ValueError) as error:
        raise PeerFormatError(f"{where}: {error}") from None
    return training


def sdfrender_state(peer_state: dict, peer: PeerNetwork, where: Path) -> dict[str, torch.Tensor]:
    """The peer's ``model_state_dict`` under sdfrender's names (``network.`` prefix), weight norm folded
    where :func:`peer_network` said."""
    if not isinstance(peer_state, dict) or not all(isinstance(v, torch.Tensor) for v in peer_state.values()):
        raise PeerFormatError(f"{where}: model_state_dict is not a dictionary of tensors")
    state = {name.removeprefix(DATA_PARALLEL_PREFIX): value for name, value in peer_state.items()}
    paper = peer.spec.attention.startswith("paper_")
    renamed = {}
    for name, value in state.items():
        if name.startswith(f"{'decoder.' if paper else ''}bn{len(peer.spec.hidden)}."):
            continue  # the output layer's layer norm, never applied (peer_network's note)
        renamed_name = _from_peer_name(name, paper)
        if renamed_name is None:
            raise PeerFormatError(f"{where}: tensor {name!r} is not part of a {'paper' if paper else 'DeepSDF'} network of specs.json")
        renamed[renamed_name] = value
    for layer in peer.folded_layers:
        prefix = f"network.decoder.layers.{layer}."
        g, v = renamed.pop(prefix + "weight_g", None), renamed.pop(prefix + "weight_v", None)
        if g is None or v is None:
            raise PeerFormatError(f"{where}: layer {layer} should hold weight-norm tensors weight_g and weight_v (specs.json norm_layers)")
        renamed[prefix + "weight"] = torch._weight_norm(v, g, 0)
    for name in list(renamed):
        if name.endswith((".weight_g", ".weight_v")):  # weight norm kept: torch's parametrization names
            base = name[: -len(".weight_g")]
            renamed[f"{base}.parametrizations.weight.original{0 if name.endswith('_g') else 1}"] = renamed.pop(name)
    return renamed


def peer_state(state: dict[str, torch.Tensor], spec: NetworkSpec) -> dict[str, torch.Tensor]:
    """sdfrender's network tensors (``network.`` prefix) under DeepSDF's Decoder names, with DataParallel's
    prefix, as DeepSDF's trainer saves them and its reconstruct.py loads them."""
    exported = {}
    for name, value in state.items():
        if not name.startswith("network.decoder."):
            continue
        name = name.removeprefix("network.decoder.")
        kind, index, rest = name.split(".", 2)
        rest = {"parametrizations.weight.original0": "weight_g", "parametrizations.weight.original1": "weight_v"}.get(rest, rest)
        exported[f"{DATA_PARALLEL_PREFIX}{'lin' if kind == 'layers' else 'bn'}{index}.{rest}"] = value.detach().clone()
    return exported


def peer_specs(spec: NetworkSpec, training: TrainingSpec, train_split: str, test_split: str) -> dict:
    """``specs.json`` of a DeepSDF Decoder for an sdfrender network without attention, encoding or local codes."""
    problems = [name for name, used in (("attention", spec.attention != "none"), ("positional encoding", spec.positional_frequencies),
                                        ("local codes", spec.local_codes), ("weight norm with layer norm", spec.weight_norm and spec.layer_norm))
                if used]
    if problems:
        raise PeerFormatError(f"only a DeepSDF decoder can be exported to DeepSDF's format; this network has {', '.join(problems)}")
    hidden = list(range(len(spec.hidden)))
    return {
        "Description": "exported by sdfrender", "DataSource": "data", "TrainSplit": train_split, "TestSplit": test_split,
        "NetworkArch": "deep_sdf_decoder",
        "NetworkSpecs": {"dims": list(spec.hidden), "dropout": hidden if spec.dropout else [], "dropout_prob": spec.dropout,
                         "norm_layers": hidden if spec.weight_norm else list(spec.layer_norm), "latent_in": list(spec.latent_in),
                         "xyz_in_all": spec.xyz_in_all, "use_tanh": spec.extra_tanh, "latent_dropout": False,
                         "weight_norm": spec.weight_norm},
        "CodeLength": spec.latent_size, "NumEpochs": training.epochs, "SamplesPerScene": training.samples_per_scene,
        "ScenesPerBatch": training.scenes_per_batch, "ClampingDistance": training.clamp_distance,
        "CodeRegularization": training.code_regularization > 0, "CodeRegularizationLambda": training.code_regularization,
        **({"CodeBound": training.code_max_norm} if training.code_max_norm else {}),
    }


def split_in_peer_order(shape_ids: list[str], dataset: str = "data") -> tuple[dict, list[int]]:
    """A split document listing ``shape_ids`` and, for each row DeepSDF enumerates from it, the index into
    ``shape_ids`` (classes in order of first appearance, each class's ids in their order)."""
    by_class: dict[str, list[int]] = {}
    for index, shape_id in enumerate(shape_ids):
        by_class.setdefault(shape_id.split("/", 1)[0], []).append(index)
    document = {dataset: {shape_class: [shape_ids[i].split("/", 1)[1] for i in rows] for shape_class, rows in by_class.items()}}
    return document, [i for rows in by_class.values() for i in rows]


def code_rows(latent_codes, count: int, latent_size: int, where: Path) -> torch.Tensor:
    """The (N, L) codes of a LatentCodes file's ``latent_codes``: an Embedding state {"weight": (N, L)}
    or DeepSDF's older tensor (N, 1, L); ``count`` and ``latent_size`` as the split and specs say."""
    rows = latent_codes.get("weight") if isinstance(latent_codes, dict) else latent_codes
    if not isinstance(rows, torch.Tensor) or rows.dim() not in (2, 3) or (rows.dim() == 3 and rows.shape[1] != 1):
        raise PeerFormatError(f"{where}: latent_codes is neither an Embedding state {{'weight': (N, L)}} nor an (N, 1, L) tensor")
    rows = rows.reshape(len(rows), -1).float()
    if rows.shape[1] != latent_size:
        raise PeerFormatError(f"{where}: codes of length {rows.shape[1]}, but specs.json says CodeLength {latent_size}")
    if len(rows) != count:
        raise PeerFormatError(f"{where}: {len(rows)} codes, but the train split lists {count} shapes")
    if not torch.isfinite(rows).all():
        raise PeerFormatError(f"{where}: codes hold NaN or infinite values")
    return rows


def _from_peer_name(name: str, paper: bool) -> str | None:
    """sdfrender's name of a peer tensor (weight norm's weight_g/weight_v kept for :func:`sdfrender_state`), or None."""
    if paper and name.startswith("transformer.layers."):
        block, sublayer, rest = name.removeprefix("transformer.layers.").split(".", 2)
        renamed = {"0.norm": "attention_norm", "0.norm_latent": "context_norm", "0.fn.to_qkv": "to_qkv", "0.fn.to_q": "to_q",
                   "0.fn.to_kv": "to_kv", "0.fn.to_out.0": "to_out", "1.norm": "feedforward_norm",
                   "1.norm_latent": "feedforward_context_norm", "1.fn.net.0": "feedforward_in", "1.fn.net.2": "feedforward_out"}
        module, _, parameter = f"{sublayer}.{rest}".rpartition(".")
        return f"network.conditioner.blocks.{block}.{renamed[module]}.{parameter}" if module in renamed else None
    decoder = name.removeprefix("decoder.") if paper else name
    if paper and decoder == name:
        return None
    kind, _, rest = decoder.partition(".")
    for prefix, ours in (("lin", "layers"), ("bn", "layer_norms")):
        if kind.startswith(prefix) and kind[len(prefix):].isdigit():
            return f"network.decoder.{ours}.{kind[len(prefix):]}.{rest}"
    return None


def _integers(value) -> bool:
    return isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)


def _index_list(network: dict, key: str, where: Path) -> list[int]:
    value = network.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value):
        raise PeerFormatError(f"{where}: NetworkSpecs.{key} must be a list of layer indices, got {value!r}")
    return value


def _flag(values: dict, key: str, default, where: Path) -> bool:
    value = values.get(key, default)
    if not isinstance(value, bool):
        raise PeerFormatError(f"{where}: {key} must be true or false, got {value!r}")
    return value


def _positive(values: dict, key: str, where: Path) -> int:
    value = values.get(key)
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise PeerFormatError(f"{where}: {key} must be a positive integer, got {value!r}")
    return value
