"""The AttentionSDF family's forward pass written in Dr.Jit with ``drjit.nn`` cooperative vectors.

It reads the tensors of :meth:`sdfrender_model.field.ShapeField.export` (weight norm
folded in, one shape's code) and the network spec, and computes the same
function as the torch module, for every variant: positional encoding, global
or locally-conditioned codes, each attention form, the DeepSDF decoder with
its skip connection. Evaluation runs inside Dr.Jit kernels (no torch), and is
differentiable with Dr.Jit's AD when built with ``layout="training"``.

For a global code the constant part of every affine layer that reads it (the
decoder's first and skip layers, the attention tokens) is folded into the
bias once: ``W [z, f] + b = W_f f + (W_z z + b)``.
"""

from __future__ import annotations

import math

import drjit as dr
import drjit.nn as nn
import numpy as np

from sdfrender_model.spec import SpecError


def unported_options(spec) -> list[str]:
    """The spec's options this port does not compute (imported networks may use them); none for
    sdfrender's own specs."""
    unported = {"layer_norm": bool(spec.layer_norm), "xyz_in_all": spec.xyz_in_all, "extra_tanh": spec.extra_tanh,
                "encoding_order by_frequency": spec.encoding_order != "by_coordinate",
                f"attention {spec.attention}": spec.attention.startswith("paper_")}
    return [name for name, used in unported.items() if used]


class CoopVecNetwork:
    def __init__(self, tensors: dict[str, np.ndarray], spec, layout: str = "inference"):
        import mitsuba as mi

        unported = unported_options(spec)
        if unported:
            raise SpecError(f"the coopvec evaluator does not compute this network's {', '.join(unported)}; use --evaluator torch")

        self.spec, self.layout = spec, layout
        self.Float, self.TensorXf = mi.Float, mi.TensorXf
        self.frequencies = spec.positional_frequencies
        self.latent = tensors["code.latent"].astype(np.float32)
        self.local = spec.local_codes
        self.attention = spec.attention
        feature_size = 3 * (1 + 2 * self.frequencies)
        if self.local:
            self.code_hidden = self._linear(tensors["code.w1"].T, tensors["code.b1"][0])
            self.code_out = self._linear(tensors["code.w2"].T, tensors["code.b2"][0] + self.latent)
        if self.attention != "none":
            self._build_attention(tensors, feature_size)
        self._build_decoder(tensors, feature_size)

    # --- building -------------------------------------------------------------------------------
    def _linear(self, weight: np.ndarray, bias: np.ndarray):
        weight = self.TensorXf(np.ascontiguousarray(weight, np.float32))
        bias = self.TensorXf(np.ascontiguousarray(bias, np.float32))
        return nn.pack(weight, bias, layout=self.layout)

    def _vector(self, values: np.ndarray) -> list:
        return [float(value) for value in values]

    def _build_attention(self, tensors: dict[str, np.ndarray], feature_size: int) -> None:
        prefix = "conditioner."
        get = lambda name: tensors[prefix + name].astype(np.float32)
        self.tokens = 1 if self.attention == "single_token" else self.spec.attention_tokens
        self.width, self.heads = self.spec.attention_width, self.spec.attention_heads
        token_size = self.spec.latent_size // self.tokens
        to_token, token_bias = get("to_token.weight"), get("to_token.bias")
        embedding = get("token_embedding")
        if self.local:
            self.to_token = self._linear(to_token, token_bias)
            self.token_embedding = [self._vector(row) for row in embedding]
        else:  # tokens = W_f f + (W_z z_k + b + e_k): one shared matvec, a constant per token
            self.to_token = self._linear(to_token[:, token_size:], np.zeros(self.width, np.float32))
            codes = self.latent.reshape(self.tokens, token_size)
            self.token_constant = [self._vector(to_token[:, :token_size] @ z + token_bias + e) for z, e in zip(codes, embedding)]
        if self.attention in ("cross_coords", "cross_latent"):
            self.to_query = self._linear(get("to_query.weight"), get("to_query.bias"))
        self.norm_query = (self._vector(get("norm_query.weight")), self._vector(get("norm_query.bias")))
        self.norm_tokens = (self._vector(get("norm_tokens.weight")), self._vector(get("norm_tokens.bias")))
        projection, projection_bias = get("attention.in_proj_weight"), get("attention.in_proj_bias")
        w = self.width
        self.project = [self._linear(projection[i * w:(i + 1) * w], projection_bias[i * w:(i + 1) * w]) for i in range(3)]
        self.project_out = self._linear(get("attention.out_proj.weight"), get("attention.out_proj.bias"))

    def _build_decoder(self, tensors: dict[str, np.ndarray], feature_size: int) -> None:
        self.latent_in = set(self.spec.latent_in)
        self.fold_code = self.attention == "none" and not self.local
        self.layers = []
        index = 0
        while f"decoder.layers.{index}.weight" in tensors:
            weight = tensors[f"decoder.layers.{index}.weight"].astype(np.float32)
            bias = tensors[f"decoder.layers.{index}.bias"].astype(np.float32)
            if self.fold_code and (index == 0 or index in self.latent_in):
                # the code occupies the columns just before the last feature_size ones
                start = weight.shape[1] - feature_size - self.spec.latent_size
                code_columns = weight[:, start:start + self.spec.latent_size]
                bias = bias + code_columns @ self.latent
                weight = np.concatenate([weight[:, :start], weight[:, start + self.spec.latent_size:]], axis=1)
            self.layers.append(self._linear(weight, bias))
            index += 1

    # --- evaluation -----------------------------------------------------------------------------
    def encode(self, points) -> list:
        """NeRF's gamma(p): (x, y, z, sin(2^i pi p_c) for c, i, cos(...) for c, i), as in sdfrender_model.encoding."""
        coordinates = [points.x, points.y, points.z]
        if self.frequencies == 0:
            return coordinates
        sines, cosines = [], []
        for value in coordinates:
            for i in range(self.frequencies):
                s, c = dr.sincos(value * ((2.0 ** i) * math.pi))
                sines.append(s)
                cosines.append(c)
        return coordinates + sines + cosines

    def __call__(self, points):
        """SDF at points (a Dr.Jit Vector3f) -> Float."""
        features = self.encode(points)
        if self.local:
            hidden = dr.maximum(nn.matvec(self.code_hidden[0], nn.CoopVec(*features), self.code_hidden[1]), 0)
            code = list(nn.matvec(self.code_out[0], hidden, self.code_out[1]))
        else:
            code = None
        if self.attention != "none":
            conditioned = self._attend(code, features)
        else:
            conditioned = [] if self.fold_code else code
        decoder_input = conditioned + features
        x = nn.CoopVec(*decoder_input)
        last = len(self.layers) - 1
        for index, (weight, bias) in enumerate(self.layers):
            if index in self.latent_in:
                x = nn.CoopVec(*list(x), *decoder_input)
            x = nn.matvec(weight, x, bias)
            if index < last:
                x = dr.maximum(x, 0)
        return dr.tanh(list(x)[0])

    def _layer_norm(self, values: list, parameters) -> list:
        gamma, beta = parameters
        mean = sum(values) / len(values)
        centred = [value - mean for value in values]
        scale = dr.rsqrt(sum(value * value for value in centred) / len(values) + 1e-5)
        return [value * scale * g + b for value, g, b in zip(centred, gamma, beta)]

    def _attend(self, code: list | None, features: list) -> list:
        if self.local:
            token_size = len(code) // self.tokens
            tokens = []
            for k in range(self.tokens):
                z = code[k * token_size:(k + 1) * token_size]
                token = list(nn.matvec(self.to_token[0], nn.CoopVec(*z, *features), self.to_token[1]))
                tokens.append([value + e for value, e in zip(token, self.token_embedding[k])])
        else:
            shared = list(nn.matvec(self.to_token[0], nn.CoopVec(*features), self.to_token[1]))
            tokens = [[value + c for value, c in zip(shared, constant)] for constant in self.token_constant]
        if self.attention in ("self", "single_token"):
            queries = tokens
        elif self.attention == "cross_coords":
            queries = [list(nn.matvec(self.to_query[0], nn.CoopVec(*features), self.to_query[1]))]
        else:
            latent = code if code is not None else [self.Float(float(value)) for value in self.latent]
            token_size = len(latent) // self.tokens
            queries = [list(nn.matvec(self.to_query[0], nn.CoopVec(*latent[k * token_size:(k + 1) * token_size]),
                                      self.to_query[1])) for k in range(self.tokens)]
        keys_in = [nn.CoopVec(*self._layer_norm(token, self.norm_tokens)) for token in tokens]
        project = lambda which, x: list(nn.matvec(self.project[which][0], x, self.project[which][1]))
        keys = [project(1, x) for x in keys_in]
        values = [project(2, x) for x in keys_in]
        head_size = self.width // self.heads
        outputs = []
        for query in queries:
            q = project(0, nn.CoopVec(*self._layer_norm(query, self.norm_query)))
            attended = [None] * self.width
            for head in range(self.heads):
                channels = range(head * head_size, (head + 1) * head_size)
                scores = [sum(q[c] * key[c] for c in channels) * (1.0 / math.sqrt(head_size)) for key in keys]
                top = scores[0]
                for score in scores[1:]:
                    top = dr.maximum(top, score)
                weights = [dr.exp(score - top) for score in scores]
                inverse_total = 1.0 / sum(weights)
                for c in channels:
                    attended[c] = sum(w * value[c] for w, value in zip(weights, values)) * inverse_total
            out = list(nn.matvec(self.project_out[0], nn.CoopVec(*attended), self.project_out[1]))
            outputs.append([a + b for a, b in zip(query, out)])
        return [sum(column) / len(outputs) for column in zip(*outputs)]
