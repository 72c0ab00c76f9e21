"""An agent's per-step network through hls4ml: its bit-accurate C simulation against torch,
with each layer's fixed-point words chosen from the ranges of its weights and activations.

hls4ml is an optional extra (``pip install 'hls4ml>=1.3,<2'``: its PyTorch frontend needs no
TensorFlow). ``hls_check`` converts the deterministic action (``onnx_policy.mean_action_network``:
features in, unclipped action out) with ``convert_from_pytorch_model`` (Vivado backend,
``io_parallel``), builds the C simulation with the machine's C++ compiler (``compile()``)
and runs it (``predict()``). Only figures hls4ml gives without vendor tools come out of
here: no synthesis, no resource or latency report.

The words (``layer_precisions``): hls4ml's own default, one ``ap_fixed<18,8>`` for every
weight, bias and result (what ``config_from_pytorch_model`` leaves at ``auto`` falls back
to it), has a step of 2^-10 = 9.8e-4 where the nn row's output weights are at most 5.4e-3:
its error reached 3.1e-2 against actions of 0.043 (issue 35). Here every word is 18 bits
(an FPGA DSP multiplier's input), with its binary point where its values need it:

- a weight or bias word: the integer bits (sign included) of the layer's largest
  |weight| (|bias|), all its other bits fraction: the largest keeps 17 significant bits, a
  weight 2^-10 of it 7;
- the input and every layer's result: the integer bits of the largest |value| along the
  given features (the trace spill's), plus ``HEADROOM_BITS`` for spills that go further;
  rounded to nearest (``AP_RND``) and saturated (``AP_SAT``), not ap_fixed's default
  truncation and wrap-around;
- a tanh's lookup table (hls4ml's only tanh): ``TABLE_SIZE`` entries over its input range
  [-4, 4) (a step of 2e-3; the table's index truncates its input to it), each entry an
  ``ap_fixed<18,1>`` (tanh is in (-1, 1): 17 fraction bits);
- the accumulators of a Dense layer stay at hls4ml's ``auto``: exact, as wide as a product
  (36 bits) plus log2 of the terms (at most 43 bits for 64 inputs, inside a DSP's 48);
- SAC's gSDE clip of its mean to [-2, 2] (a ``Hardtanh``, which hls4ml's PyTorch frontend
  does not take) is the saturation of the mean's result word, ``ap_fixed<18,2>`` over
  [-2, 2 - 2^-16];
- SAC's and TQC's output squash (the ``Tanh`` that ends their network) is applied to the C
  simulation's output in float, outside the network, as the command's clip is: a table's
  input step of 8 / ``TABLE_SIZE`` = 4.9e-4 is an error of up to 4.9e-4 at the squash's
  unit slope, more than 1 % of the few-percent commands a trained actor gives; the
  firmware squashes (or clips) the command with its own resolution. tanh is 1-Lipschitz, so
  the check's error of the squashed action is at most the network's own.
"""

from __future__ import annotations

import io
import math
import tempfile
import time
from contextlib import redirect_stdout
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.policies import BasePolicy

from mu2e_ablate.deploy.onnx_policy import mean_action_network, torch_actions

INSTALL = "hls_check needs hls4ml (an optional extra): pip install 'hls4ml>=1.3,<2'"
WORD_BITS = 18
"""Every weight, bias, input and result word [bits]: an FPGA DSP multiplier's input."""
HEADROOM_BITS = 1
"""Integer bits of an input or result word over its largest |value| along the trace."""
TABLE_SIZE = 16384
"""Entries of each tanh's lookup table, over its input range [-4, 4)."""
TABLE_PRECISION = f"ap_fixed<{WORD_BITS},1,AP_RND,AP_SAT>"
"""A tanh table's entry: tanh in (-1, 1), all bits but the sign fraction."""
SHARE_OF_ACTION = 0.01
"""The largest |hls - torch| an hls build may have, as a share of the largest |action| along
the trace (issue 35's target for the nn row: 1 %)."""


def _hls4ml() -> Any:
    try:
        import hls4ml
    except ImportError:
        raise ImportError(INSTALL) from None
    return hls4ml


def integer_bits(peak: float) -> int:
    """The integer bits, sign included, of a signed fixed-point word that holds +-``peak``:
    the least ``I`` with 2^(I-1) > peak (negative for a peak below 1/4: all fraction bits)."""
    if not peak > 0:
        return 1
    return math.floor(math.log2(peak)) + 2


def fixed(integer: int, *, rounded: bool = True) -> str:
    """The ``ap_fixed`` string of a ``WORD_BITS`` word with ``integer`` integer bits."""
    modes = ",AP_RND,AP_SAT" if rounded else ""
    return f"ap_fixed<{WORD_BITS},{integer}{modes}>"


def _clip_of(module: torch.nn.Module) -> float | None:
    """The symmetric clip of a ``Hardtanh`` whose range a saturated word holds exactly
    ([-2^k, 2^k)), else None."""
    if not isinstance(module, torch.nn.Hardtanh):
        return None
    c = float(module.max_val)
    if float(module.min_val) != -c or not c > 0 or 2.0 ** round(math.log2(c)) != c:
        raise TypeError(f"hls export takes a Hardtanh of [-2^k, 2^k], not {module}")
    return c


@dataclass
class HlsNetwork:
    """The network hls4ml converts (``mean_action_network`` without its power-of-two clips,
    which become the saturation of the word before them) and the peaks that size its words."""

    mlp: torch.nn.Sequential
    peaks: dict[int, float]
    """Per layer index of ``mlp``: the largest |output| along the features."""
    input_peak: float
    clips: dict[int, float] = field(default_factory=dict)
    """Per layer index of ``mlp``: the clip its result word saturates at."""
    squash: bool = False
    """The network's output ``Tanh`` (SAC's, TQC's) left out of ``mlp``: applied to its
    output in float."""


def hls_network(policy: BasePolicy, features: np.ndarray) -> HlsNetwork:
    """``policy``'s deterministic action as hls4ml takes it, with its activations' peaks on
    ``features`` (batch, n)."""
    layers: list[torch.nn.Module] = []
    clips: dict[int, float] = {}
    for module in mean_action_network(policy):
        clip = _clip_of(module)
        if clip is None:
            layers.append(module)
        else:
            clips[len(layers) - 1] = clip
    squash = bool(layers) and isinstance(layers[-1], torch.nn.Tanh)
    if squash:  # the output squash, outside the network (module docstring)
        layers.pop()
    mlp = torch.nn.Sequential(*layers).eval()
    x = torch.from_numpy(np.ascontiguousarray(features, dtype=np.float32))
    peaks = {}
    with torch.no_grad():
        for i, layer in enumerate(mlp):
            x = layer(x)
            if i in clips:
                x = x.clamp(-clips[i], clips[i])
            peaks[i] = float(x.abs().max())
    return HlsNetwork(mlp, peaks, float(np.abs(features).max()), clips, squash)


def layer_precisions(net: HlsNetwork, config: dict[str, Any]) -> dict[str, dict[str, str]]:
    """Set the words of every layer of ``config`` (``config_from_pytorch_model(...,
    granularity='name', backend='Vivado')`` of ``net.mlp``) as the module docstring says;
    the words set, per hls4ml layer name."""
    names = list(config["LayerName"])
    # hls4ml names the input "input_1" and a Sequential's child i "_i", in order
    first, *rest = names
    if len(rest) != len(net.mlp) or any(n != f"_{i}" for i, n in enumerate(rest)):
        raise TypeError(
            f"hls4ml named the layers {names}: expected input then _0.._{len(net.mlp) - 1}"
        )
    chosen: dict[str, dict[str, str]] = {
        first: {"result": fixed(integer_bits(net.input_peak) + HEADROOM_BITS)}
    }
    for i, layer in enumerate(net.mlp):
        name, words = f"_{i}", {}
        if isinstance(layer, torch.nn.Linear):
            weight = float(layer.weight.detach().abs().max())
            bias = float(layer.bias.detach().abs().max()) if layer.bias is not None else 0.0
            words["weight"] = fixed(integer_bits(weight))
            words["bias"] = fixed(integer_bits(bias) if bias > 0 else integer_bits(net.peaks[i]))
        if isinstance(layer, torch.nn.Tanh):
            words["result"] = TABLE_PRECISION  # tanh's values, as its table's
            words["table"] = TABLE_PRECISION
            config["LayerName"][name]["TableSize"] = TABLE_SIZE
        elif i in net.clips:  # the clip is this word's saturation
            words["result"] = fixed(integer_bits(net.clips[i]) - 1)
        else:
            words["result"] = fixed(integer_bits(net.peaks[i]) + HEADROOM_BITS)
        chosen[name] = words
    for name, words in chosen.items():
        config["LayerName"][name]["Precision"].update(words)
    return chosen


@dataclass(frozen=True)
class HlsCheck:
    """hls4ml's C simulation of a network against the agent, on the trace's features."""

    max_abs_error: float
    """max |hls - agent| of the unclipped action [normalised command]."""
    max_abs_action: float
    """max |agent's action| along the features [normalised command]."""
    tolerance: float
    """``SHARE_OF_ACTION`` of ``max_abs_action``: the largest error accepted."""
    precisions: dict[str, dict[str, str]]
    """The words set per hls4ml layer (accumulators: hls4ml's exact ``auto``)."""
    table_size: int | None
    """Entries of the tanh tables (None: no tanh)."""
    compile_seconds: float
    """hls4ml's ``compile()`` (g++ of the C simulation) [s]."""
    rows: int

    @property
    def ok(self) -> bool:
        return self.max_abs_error <= self.tolerance

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "hls4ml": _hls4ml().__version__, "backend": "Vivado"}


def hls_actions(
    policy: BasePolicy,
    features: np.ndarray,
    *,
    output_dir: Path | None = None,
    adjust: Any = None,
) -> tuple[np.ndarray, dict[str, dict[str, str]], int | None, float]:
    """hls4ml's C simulation of ``policy``'s deterministic action on ``features`` (batch, n):
    ((batch, 1) float64 unclipped actions, the words set per layer, the largest tanh table's
    entries (None: no tanh), compile seconds).

    ``output_dir``: hls4ml's project (a temporary directory by default); ``adjust``: called
    with the config after the words are set (to try other words).

    Raises:
        ImportError: hls4ml is not installed (the message says how to install it).
        TypeError: a network hls4ml or this module does not take (the message names it).
    """
    hls4ml = _hls4ml()
    x = np.ascontiguousarray(features, dtype=np.float32)
    net = hls_network(policy, x)
    config = hls4ml.utils.config_from_pytorch_model(
        net.mlp,
        input_shape=(x.shape[1],),
        granularity="name",
        backend="Vivado",
        default_precision=fixed(1),
    )
    chosen = layer_precisions(net, config)
    if adjust is not None:
        adjust(config)
    tables = [
        int(layer["TableSize"]) for layer in config["LayerName"].values() if "TableSize" in layer
    ]
    # hls4ml prints its topology and progress: keep them off the command's output
    with tempfile.TemporaryDirectory(prefix="hls4ml-") as scratch, redirect_stdout(io.StringIO()):
        model = hls4ml.converters.convert_from_pytorch_model(
            net.mlp,
            hls_config=config,
            output_dir=str(output_dir or Path(scratch) / "prj"),
            backend="Vivado",
            io_type="io_parallel",
        )
        start = time.perf_counter()
        model.compile()
        seconds = time.perf_counter() - start
        actions = np.asarray(model.predict(x), dtype=np.float64).reshape(len(x), 1)
    if net.squash:
        actions = np.tanh(actions)
    return actions, chosen, max(tables, default=None), seconds


def hls_check(
    policy: BasePolicy, features: np.ndarray, *, output_dir: Path | None = None, adjust: Any = None
) -> HlsCheck:
    """``hls_actions`` against the agent's own action (``onnx_policy.torch_actions``) on
    ``features``: the largest error, the largest action and the tolerance
    (``SHARE_OF_ACTION`` of it)."""
    hls, chosen, table_size, seconds = hls_actions(
        policy, features, output_dir=output_dir, adjust=adjust
    )
    agent = torch_actions(policy, features).astype(np.float64)
    peak = float(np.max(np.abs(agent)))
    return HlsCheck(
        max_abs_error=float(np.max(np.abs(hls - agent))),
        max_abs_action=peak,
        tolerance=SHARE_OF_ACTION * peak,
        precisions=chosen,
        table_size=table_size,
        compile_seconds=seconds,
        rows=len(features),
    )


def hls_error(policy: BasePolicy, features: np.ndarray, **kwargs: Any) -> float:
    """max |hls4ml C simulation - agent| of the unclipped action over the rows of
    ``features``, in units of the normalised command (``hls_check``)."""
    return hls_check(policy, features, **kwargs).max_abs_error
