"""The reversible per-instance patch mechanism shared by every adapter."""

import copy

import pytest
import torch
from torch import nn

from imatcher_core.plugin.patching import adapter_state_dict, apply_patch, get_patch, is_patched, remove_patch


class Head(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 3)
        self.register_buffer("reflect", torch.diag(torch.tensor([1.0, 1.0, -1.0])))

    def forward(self, x):
        return self.lin(x) @ self.reflect


class Model(nn.Module):
    def __init__(self):
        super().__init__()
        self.head = Head()

    def forward(self, x):
        return self.head(x)


def new_forward(self, x):
    return self.extra(self.lin(x))


def patch(model):
    return apply_patch(model, "test", {"k": 1}, [(model.head, {"forward": new_forward}, {"extra": nn.Linear(3, 3)})])


def test_patch_is_per_instance_and_reversible():
    torch.manual_seed(0)
    a, b = Model(), Model()
    x = torch.randn(4, 3)
    before = a(x)
    patch(a)
    assert is_patched(a) and not is_patched(b)
    assert type(b.head) is Head and type(a.head) is not Head and isinstance(a.head, Head)
    assert not torch.equal(a(x), before)
    remove_patch(a)
    assert type(a) is Model and type(a.head) is Head and not hasattr(a.head, "extra")
    assert torch.equal(a(x), before)
    assert list(a.state_dict()) == list(b.state_dict())


def test_idempotent_and_state_dict_visible():
    m = Model()
    patch(m)
    patch(m)
    assert sum(1 for n, _ in m.named_modules() if n.endswith("extra")) == 1
    assert "head.extra.weight" in m.state_dict()
    assert set(adapter_state_dict(m)) == {"head.extra.weight", "head.extra.bias"}
    assert any(p is m.head.extra.weight for p in m.parameters())
    assert get_patch(m).options == {"k": 1}


def test_checkpoints_load_both_ways():
    torch.manual_seed(0)
    original = Model()
    ckpt = original.state_dict()
    patched = Model()
    patch(patched)
    patched.load_state_dict(ckpt)  # an upstream checkpoint, strict
    assert torch.equal(patched.head.lin.weight, original.head.lin.weight)
    other = Model()
    patch(other)
    other.load_state_dict(patched.state_dict())  # a patched checkpoint into a fresh patch
    assert torch.equal(other.head.extra.weight, patched.head.extra.weight)
    with pytest.raises(RuntimeError):
        other.load_state_dict({**patched.state_dict(), "head.extra.bogus": torch.zeros(1)})


def test_deepcopy_and_to():
    m = Model()
    patch(m)
    c = copy.deepcopy(m)
    x = torch.randn(2, 3)
    assert torch.equal(c(x), m(x)) and is_patched(c)
    m.to(torch.float64)
    assert m.head.extra.weight.dtype == torch.float64


def test_refuses_foreign_module():
    m = Model()
    with pytest.raises(ValueError, match="not a submodule"):
        apply_patch(m, "t", {}, [(Head(), {}, {})])
