"""Where and in which arithmetic a run computes: the device, fp32 or bf16 autocast ("auto" per device),
and the training forward that runs under it (`TrainForward`: bf16 copies of frozen weights, torch.compile).
"""

from __future__ import annotations

import logging
import time
from contextlib import nullcontext
from typing import Any

import torch
from torch import Tensor, nn
from torch.func import functional_call

from orchestrator.machine import cpu_has_native_bf16

log = logging.getLogger(__name__)

# Modules whose weights autocast casts to bf16 at every call (their ops are on its lower-precision
# list); other parameters (LayerNorm, BatchNorm, tokens, positions) are used as they are.
AUTOCAST_CAST_MODULES = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.Conv3d)


def resolve_device(name: str | None) -> torch.device:
    """The named device, else the GPU when there is one, else the CPU."""
    if name:
        return torch.device(name)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def bf16_pays_on_cpu() -> bool:
    """Whether CPU bf16 autocast is the measured-faster choice on this CPU (native bf16 units;
    the rule lives torch-free in orchestrator.machine, where the launcher reads it too)."""
    return cpu_has_native_bf16()


def resolve_precision(precision: str, *, device: torch.device) -> str:
    """"auto" -> "bf16" on a GPU with bf16 support and on a CPU with native bf16 units, else "fp32"."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if bf16_pays_on_cpu() else "fp32"


def autocast(device: torch.device, precision: str) -> Any:
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return nullcontext()


class TrainForward:
    """The model's training forward: `forward(*inputs)` == `model(*inputs)` under the run's precision.

    In bf16, autocast casts every fp32 weight to bf16 at each call and caches only casts of
    weights that require grad, so the frozen blocks' weights would be re-cast at every step. Here
    the frozen weights of the modules autocast casts (`AUTOCAST_CAST_MODULES`) are cast once and
    passed to the forward in place of the fp32 ones (torch.func.functional_call): the same
    round-to-nearest `.to(bfloat16)` autocast applies, so the step's numbers are bit-identical
    (tests/orchestrator/train/test_precision.py). The module keeps its fp32 parameters: state
    dicts, checkpoints and the fp32 evaluation see exactly what they saw before. A copy is remade
    when its weight changes in place (a resumed or loaded state dict bumps the tensor's version).

    With `compile`, the forward is `torch.compile`d (inductor) on the first call; how long that
    took is logged and kept in `compile_s`.
    """

    def __init__(self, model: nn.Module, *, device: torch.device, precision: str, compile: bool = False) -> None:
        self.model, self.device, self.precision = model, device, precision
        self.frozen = frozen_cast_weights(model) if precision == "bf16" else {}
        self._copies: dict[str, tuple[int, int, Tensor]] = {}
        self._fn = torch.compile(self._call) if compile else self._call
        self._compiled = compile
        self.compile_s: float | None = None

    def _call(self, params: dict[str, Tensor], inputs: tuple[Any, ...]) -> Any:
        return functional_call(self.model, params, inputs) if params else self.model(*inputs)

    def bf16_copies(self) -> dict[str, Tensor]:
        """{name: bf16 copy} of the frozen weights, remade where the fp32 weight changed."""
        for name, p in self.frozen.items():
            key = (p._version, p.data_ptr())
            cached = self._copies.get(name)
            if cached is None or cached[:2] != key:
                self._copies[name] = (*key, p.detach().to(torch.bfloat16))
        return {name: c[2] for name, c in self._copies.items()}

    def __call__(self, *inputs: Any) -> Any:
        t0 = time.perf_counter()
        with autocast(self.device, self.precision):
            out = self._fn(self.bf16_copies() if self.frozen else {}, inputs)
        if self._compiled and self.compile_s is None:
            self.compile_s = time.perf_counter() - t0
            log.info("torch.compile: first training forward took %.1f s (compilation included)", self.compile_s)
        return out


def frozen_cast_weights(model: nn.Module) -> dict[str, nn.Parameter]:
    """{name: parameter} of the fp32 weights and biases that autocast would cast and that do not train."""
    out: dict[str, nn.Parameter] = {}
    for mod_name, mod in model.named_modules():
        if not isinstance(mod, AUTOCAST_CAST_MODULES):
            continue
        for p_name, p in mod.named_parameters(recurse=False):
            if not p.requires_grad and p.dtype == torch.float32:
                out[f"{mod_name}.{p_name}" if mod_name else p_name] = p
    return out
