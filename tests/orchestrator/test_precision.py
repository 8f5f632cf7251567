"""The training forward under bf16: one cast of the frozen weights, the same numbers as plain autocast."""

from __future__ import annotations

import copy

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from models.i2ploc import build_model
from orchestrator.config import resolve_config
from orchestrator.train.precision import TrainForward, autocast, frozen_cast_weights

CPU = torch.device("cpu")
# The tiny preset with one of its two ViT blocks frozen, as the paper freezes the first 8 of 12.
CFG = resolve_config(preset="tiny", overrides={"model.image_trainable_blocks": 1}).model


class CountCasts(TorchDispatchMode):
    """Counts dtype casts (aten._to_copy) by the shape of the tensor cast."""

    def __init__(self) -> None:
        super().__init__()
        self.shapes: list[tuple[int, ...]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func is torch.ops.aten._to_copy.default:
            self.shapes.append(tuple(args[0].shape))
        return func(*args, **(kwargs or {}))


def _inputs() -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    return (torch.randn(3, 3, *CFG.image_size, generator=g),
            torch.randn(3, CFG.point_tokens, CFG.group_size, 3, generator=g),
            torch.randn(3, CFG.point_tokens, 3, generator=g) * 5)


def _step(forward, model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """One forward + backward; every output and every gradient, by name."""
    model.zero_grad(set_to_none=True)
    img, pc = forward(*_inputs())
    loss = (img.descriptor.float() * pc.descriptor.float()).sum() + img.tokens.float().square().mean()
    loss.backward()
    out = {f"{t}.{n}": getattr(o, n).detach() for t, o in (("img", img), ("pc", pc))
           for n in ("descriptor", "tokens", "saliency")}
    out.update({f"grad.{n}": p.grad for n, p in model.named_parameters() if p.grad is not None})
    return out


def _plain_autocast(model: torch.nn.Module):
    def forward(*inputs):
        with autocast(CPU, "bf16"):
            return model(*inputs)
    return forward


@pytest.fixture()
def models() -> tuple[torch.nn.Module, torch.nn.Module]:
    torch.manual_seed(0)
    model = build_model(CFG).train()
    return model, copy.deepcopy(model)


def test_frozen_weights_are_the_frozen_blocks_linears() -> None:
    torch.manual_seed(0)
    names = set(frozen_cast_weights(build_model(CFG)))
    assert names == {f"image_tower.blocks.0.{m}.{p}" for m in ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")
                     for p in ("weight", "bias")}


def test_bf16_step_with_the_frozen_copies_is_bit_identical_to_plain_autocast(models) -> None:
    plain_model, cached_model = models
    forward = TrainForward(cached_model, device=CPU, precision="bf16")
    for _ in range(2):  # the second step reuses the copies made in the first
        plain, cached = _step(_plain_autocast(plain_model), plain_model), _step(forward, cached_model)
        assert plain.keys() == cached.keys() and any(k.startswith("grad.image_tower.blocks.1") for k in plain)
        for key in plain:
            assert torch.equal(plain[key], cached[key]), key
        with torch.no_grad():  # an optimiser-like update of the trainable weights between steps
            for a, b in zip(plain_model.parameters(), cached_model.parameters(), strict=True):
                if a.grad is not None:
                    a.sub_(0.1 * a.grad)
                    b.sub_(0.1 * b.grad)


def test_the_frozen_weights_are_cast_once_not_at_every_step(models) -> None:
    plain_model, cached_model = models
    forward = TrainForward(cached_model, device=CPU, precision="bf16")
    frozen_shapes = sorted(tuple(p.shape) for p in forward.frozen.values())
    _step(forward, cached_model)  # makes the copies
    counts = {}
    for name, fn, model in (("plain", _plain_autocast(plain_model), plain_model), ("cached", forward, cached_model)):
        with CountCasts() as c:
            _step(fn, model)
        counts[name] = c.shapes
    assert len(counts["plain"]) - len(counts["cached"]) == len(frozen_shapes) == 8
    for shape in frozen_shapes:  # each frozen weight's cast is the one that is gone
        assert counts["plain"].count(shape) == counts["cached"].count(shape) + frozen_shapes.count(shape)


def test_state_dict_stays_fp32_and_loaded_weights_are_recast(models) -> None:
    plain_model, cached_model = models
    forward = TrainForward(cached_model, device=CPU, precision="bf16")
    before = {k: v.clone() for k, v in cached_model.state_dict().items()}
    _step(forward, cached_model)
    state = cached_model.state_dict()
    assert all(v.dtype == before[k].dtype and torch.equal(v, before[k]) for k, v in state.items()
               if k.startswith("image_tower.blocks.0."))  # frozen: untouched, still fp32
    assert state["image_tower.blocks.0.attn.qkv.weight"].dtype == torch.float32
    # New frozen weights (a resumed checkpoint, a pretrained ViT) replace the copies made before.
    new = {k: v + 0.01 if k.startswith("image_tower.blocks.0.") and v.is_floating_point() else v
           for k, v in state.items()}
    plain_model.load_state_dict(new)
    cached_model.load_state_dict(new)
    plain, cached = _step(_plain_autocast(plain_model), plain_model), _step(forward, cached_model)
    for key in plain:
        assert torch.equal(plain[key], cached[key]), key
    # Evaluation (fp32, the module itself) is unaffected by the training forward's copies.
    cached_model.eval()
    plain_model.eval()
    with torch.no_grad():
        a, b = cached_model(*_inputs()), plain_model(*_inputs())
    assert a[0].descriptor.dtype == torch.float32 and torch.equal(a[0].descriptor, b[0].descriptor)


def test_fp32_forward_is_the_model_itself(models) -> None:
    plain_model, fp32_model = models
    forward = TrainForward(fp32_model, device=CPU, precision="fp32")
    assert forward.frozen == {}
    plain, got = _step(plain_model, plain_model), _step(forward, fp32_model)
    for key in plain:
        assert got[key].dtype == torch.float32 and torch.equal(plain[key], got[key]), key


@pytest.mark.slow  # inductor compiles for tens of seconds even for this small module
def test_compiled_forward_matches_the_eager_one_in_bf16() -> None:
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.GELU(), torch.nn.Linear(16, 4))
    model[0].requires_grad_(False)  # a frozen layer: its bf16 copy goes through the compiled call
    twin = copy.deepcopy(model)
    x = torch.randn(5, 8)
    eager = TrainForward(model, device=CPU, precision="bf16")
    compiled = TrainForward(twin, device=CPU, precision="bf16", compile=True)
    for _ in range(2):
        a, b = eager(x), compiled(x)
        a.float().square().sum().backward()
        b.float().square().sum().backward()
        assert b.dtype == torch.bfloat16
        torch.testing.assert_close(a, b, atol=2e-2, rtol=2e-2)
        torch.testing.assert_close(model[2].weight.grad, twin[2].weight.grad, atol=5e-2, rtol=5e-2)
    assert compiled.compile_s is not None and compiled.compile_s > 0
