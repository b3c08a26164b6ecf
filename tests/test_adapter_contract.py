"""One adapter behaviour everywhere: the same contract checked on a tiny model of each of the four baselines.

DCP and RPMNet are learning3d's; GeoTransformer and LoGDesc are the adapters' stand-ins
(``adapters/*/tests/standin``), imported in isolation.
"""

from __future__ import annotations

import copy
import importlib
import pickle
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import imatcher_dcp
import imatcher_geotransformer
import imatcher_logdesc
import imatcher_rpmnet
import pytest
import torch
from torch import nn

from imatcher_core.plugin import Adapter, adapter_state_dict, apply_patch, get_patch, unwrap_parallel
from imatcher_core.plugin.testing import isolated_import_path, load_module

ADAPTERS_DIR = Path(__file__).resolve().parents[1] / "adapters"


@dataclass
class Kind:
    """A baseline: its adapter module, a tiny model, two option sets and a deterministic forward."""

    name: str
    module: ModuleType
    make: Callable[[], nn.Module]
    run: Callable[[nn.Module], torch.Tensor]
    first: dict[str, Any]  # options of the first patch (iMatcher)
    second: dict[str, Any]  # other options (Sinkhorn)

    @property
    def adapter(self) -> Adapter:
        return self.module.ADAPTER


def _cloud(n: int, seed: int) -> torch.Tensor:
    return torch.rand(1, n, 3, generator=torch.Generator().manual_seed(seed)) - 0.5


def _dcp() -> Kind:
    from learning3d.models import DCP, DGCNN

    def make() -> nn.Module:
        torch.manual_seed(0)
        return DCP(feature_model=DGCNN(emb_dims=32)).eval()

    return Kind("dcp", imatcher_dcp, make, lambda net: imatcher_dcp.estimate(net, _cloud(24, 1), _cloud(24, 2)),
                {"matcher": "imatcher", "k": 4, "feature_dim": 32}, {"matcher": "sinkhorn"})


def _rpmnet() -> Kind:
    from learning3d.models import PPFNet, RPMNet

    def make() -> nn.Module:
        torch.manual_seed(0)
        return RPMNet(feature_model=PPFNet(emb_dims=32, radius=0.5, num_neighbors=8)).eval()

    def run(net: nn.Module) -> torch.Tensor:
        return imatcher_rpmnet.estimate(net, _cloud(24, 1), _cloud(24, 2), max_iterations=1)

    return Kind("rpmnet", imatcher_rpmnet, make, run, {"matcher": "imatcher", "k": 4, "feature_dim": 32},
                {"matcher": "sinkhorn"})


def _geotransformer() -> Kind:
    standin = ADAPTERS_DIR / "geotransformer" / "tests" / "standin"
    mod = load_module(standin / "experiments" / "geotransformer.standin" / "model.py", "imatcher_contract_geotr_model")

    def make() -> nn.Module:
        torch.manual_seed(0)
        return mod.create_model(mod.make_cfg()).eval()

    return Kind("geotransformer", imatcher_geotransformer, make, lambda m: m(mod.make_batch(1))["matching_scores"],
                {"matcher": "imatcher", "k": 3, "chunk_size": 2}, {"matcher": "sinkhorn"})


def _logdesc() -> Kind:
    mod = importlib.import_module("models.LoGDesc_reg")

    def make() -> nn.Module:
        torch.manual_seed(0)
        return mod.LoGDesc_reg({"descriptor_dim": 12}).double().eval()

    return Kind("logdesc", imatcher_logdesc, make, lambda m: m(mod.make_batch(1))["scores"],
                {"matcher": "imatcher", "k": 4}, {"matcher": "sinkhorn"})


_KINDS = {
    "dcp": (_dcp, None, ()),
    "rpmnet": (_rpmnet, None, ()),
    "geotransformer": (_geotransformer, ADAPTERS_DIR / "geotransformer" / "tests" / "standin", ("geotransformer",)),
    "logdesc": (_logdesc, ADAPTERS_DIR / "logdesc" / "tests" / "standin", ("models",)),
}


@pytest.fixture(params=sorted(_KINDS))
def kind(request: pytest.FixtureRequest) -> Iterator[Kind]:
    build, standin, top_level = _KINDS[request.param]
    if standin is None:
        yield build()
        return
    with isolated_import_path(standin, top_level):
        yield build()


def _patch(kind: Kind, model: nn.Module, options: dict[str, Any]) -> nn.Module:
    opts = dict(options)
    return kind.module.patch(model, opts.pop("matcher"), **opts)


def _children(model: nn.Module) -> list[nn.Module]:
    """The modules the patch added (the matcher layers), in order."""
    record = get_patch(unwrap_parallel(model))
    assert record is not None
    return [getattr(module, name) for module, _, added in record.changed for name in added]


def _output(kind: Kind, model: nn.Module) -> torch.Tensor:
    with torch.no_grad():
        return kind.run(model)


def _other(kind: Kind) -> str:
    return "rpmnet" if kind.name == "dcp" else "dcp"


def test_public_functions_are_the_adapters(kind: Kind) -> None:
    for name in ("unpatch", "is_patched", "patched"):
        assert getattr(kind.module, name) == getattr(kind.adapter, name)
    assert kind.adapter.name == f"imatcher_{kind.name}" == kind.module.__name__


def test_unpatch_of_an_unpatched_model_is_a_noop(kind: Kind) -> None:
    model = kind.make()
    cls, before = type(model), _output(kind, model)
    assert kind.module.unpatch(model) is model
    assert type(model) is cls and not kind.module.is_patched(model) and get_patch(model) is None
    assert torch.equal(_output(kind, model), before)


def test_a_model_patched_by_another_adapter_is_refused(kind: Kind) -> None:
    model = kind.make()
    other = _other(kind)
    apply_patch(model, other, {"matcher": "sinkhorn"}, [])
    message = f"the model is patched by imatcher_{other}, not imatcher_{kind.name}"
    assert not kind.module.is_patched(model)
    with pytest.raises(ValueError, match=message):
        kind.module.unpatch(model)
    with pytest.raises(ValueError, match=message):
        _patch(kind, model, kind.first)
    with pytest.raises(ValueError, match=message), kind.module.patched(model, **kind.second):
        pass
    assert get_patch(model).tag == other  # untouched


def test_patching_twice_same_options_is_a_noop_other_options_replace(kind: Kind) -> None:
    model = kind.make()
    assert _patch(kind, model, kind.first) is model
    cls, children, record = type(model), _children(model), get_patch(model)
    _patch(kind, model, kind.first)
    assert type(model) is cls and get_patch(model) is record
    assert all(a is b for a, b in zip(_children(model), children, strict=True))
    _patch(kind, model, kind.second)
    assert get_patch(model).options["matcher"] == "sinkhorn"
    assert not any(a is b for a in _children(model) for b in children)
    kind.module.unpatch(model)
    assert not kind.module.is_patched(model)


def test_unknown_matcher(kind: Kind) -> None:
    with pytest.raises(ValueError, match=f"unknown matcher 'bogus' for imatcher_{kind.name}; valid matchers"):
        kind.module.patch(kind.make(), "bogus")


@pytest.mark.parametrize("not_a_model", [{"head": 1}, None, "net", [torch.nn.Linear(2, 2)]],
                         ids=["dict", "none", "str", "list"])
def test_a_model_that_is_not_a_module_gets_a_type_error(kind: Kind, not_a_model: object) -> None:
    for call in (lambda: kind.module.patch(not_a_model, kind.first["matcher"]),
                 lambda: kind.module.unpatch(not_a_model), lambda: kind.module.is_patched(not_a_model)):  # fmt: skip
        with pytest.raises(TypeError, match=f"model must be a torch.nn.Module .*got {type(not_a_model).__name__}"):
            call()


def test_patched_unpatches_an_unpatched_model_on_exit(kind: Kind) -> None:
    model = kind.make()
    cls, before = type(model), _output(kind, model)
    with kind.module.patched(model, **kind.first) as same:
        assert same is model and kind.module.is_patched(model)
        _output(kind, model)
    assert type(model) is cls and get_patch(model) is None
    assert torch.equal(_output(kind, model), before)


def test_patched_restores_the_previous_patch_options_and_weights(kind: Kind) -> None:
    model = kind.make()
    _patch(kind, model, kind.first)
    with torch.no_grad():  # "trained" weights
        for p in _children(model)[0].parameters():
            p.add_(0.01)
    options, children = dict(get_patch(model).options), _children(model)
    weights = {k: v.clone() for k, v in adapter_state_dict(model).items()}
    before = _output(kind, model)
    with kind.module.patched(model, **kind.second):
        assert get_patch(model).options["matcher"] == "sinkhorn"
        _output(kind, model)
    assert get_patch(model).options == options
    assert all(a is b for a, b in zip(_children(model), children, strict=True))
    after = adapter_state_dict(model)
    assert set(after) == set(weights) and all(torch.equal(after[k], weights[k]) for k in weights)
    assert torch.equal(_output(kind, model), before)
    with kind.module.patched(model, **kind.first):  # the same options: the same patch inside and after
        assert all(a is b for a, b in zip(_children(model), children, strict=True))
    assert get_patch(model).options == options and all(a is b for a, b in zip(_children(model), children))


def test_patched_restores_the_previous_patch_when_the_body_raises(kind: Kind) -> None:
    model = kind.make()
    _patch(kind, model, kind.first)
    record = get_patch(model)
    with pytest.raises(KeyError), kind.module.patched(model, **kind.second):
        raise KeyError("boom")
    assert get_patch(model) is record


def test_data_parallel_is_unwrapped(kind: Kind) -> None:
    model = kind.make()
    wrapped = nn.DataParallel(model)
    assert _patch(kind, wrapped, kind.first) is wrapped
    assert kind.module.is_patched(wrapped) and kind.module.is_patched(model)
    if not torch.cuda.is_available():  # on a CPU-only machine DataParallel runs the module itself
        assert torch.equal(_output(kind, wrapped), _output(kind, model))
    with kind.module.patched(wrapped, **kind.second):
        assert get_patch(model).options["matcher"] == "sinkhorn"
    assert get_patch(model).options["matcher"] == "imatcher"
    assert kind.module.unpatch(wrapped) is wrapped and not kind.module.is_patched(model)


def _fake_ddp(module: nn.Module) -> nn.parallel.DistributedDataParallel:
    """A DistributedDataParallel holding ``module``, without a process group (only ``.module`` is set)."""
    ddp = nn.parallel.DistributedDataParallel.__new__(nn.parallel.DistributedDataParallel)
    nn.Module.__init__(ddp)
    ddp.module = module
    return ddp


def test_distributed_data_parallel_is_unwrapped(kind: Kind) -> None:
    model = kind.make()
    ddp = _fake_ddp(model)
    assert unwrap_parallel(ddp) is model and unwrap_parallel(nn.DataParallel(ddp)) is model
    _patch(kind, ddp, kind.first)
    assert kind.module.is_patched(ddp) and kind.module.is_patched(model)
    kind.module.unpatch(ddp)
    assert get_patch(model) is None


def test_pickling_is_refused_deepcopy_gives_an_independent_patched_copy(kind: Kind) -> None:
    model = kind.make()
    _patch(kind, model, kind.first)
    with pytest.raises(RuntimeError, match="save the state_dict instead"):
        pickle.dumps(model)
    with pytest.raises(RuntimeError, match="save the state_dict instead"):
        pickle.dumps(nn.Sequential(model))
    twin = copy.deepcopy(model)
    assert kind.module.is_patched(twin) and type(twin) is not type(model)
    assert type(twin).__mro__[1] is type(model).__mro__[1]  # the same original class
    assert not any(a is b for a in _children(twin) for b in _children(model))
    assert torch.equal(_output(kind, twin), _output(kind, model))
    original = type(model).__mro__[1]
    kind.module.unpatch(twin)
    assert type(twin) is original and kind.module.is_patched(model)
    try:  # unpatched: picklable again (a stand-in loaded from its path has no importable class)
        assert isinstance(pickle.loads(pickle.dumps(twin)), original)
    except pickle.PicklingError:
        assert kind.name == "geotransformer"


def test_one_preset_versus_config_rule(kind: Kind) -> None:
    """Every adapter: ``preset=`` or ``config=`` (the kit's check_preset_or_config), keyword fields change either."""
    from imatcher_core.matcher import IMatcher

    preset = next(iter(kind.module.PRESETS))
    fields = {k: v for k, v in kind.first.items() if k in ("k", "feature_dim")}
    config = kind.module.PRESETS[preset].matcher.replace(**fields)
    model = kind.make()
    with pytest.raises(ValueError, match=r"give preset= or config=, not both"):
        kind.module.patch(model, "imatcher", preset=preset, config=config)
    assert not kind.module.is_patched(model)
    kind.module.patch(model, "imatcher", config=config.replace(k=fields["k"] + 1), k=fields["k"])
    matcher = next(m for m in model.modules() if isinstance(m, IMatcher))
    assert matcher.config.k == fields["k"]  # the keyword field changes the given config
    assert matcher.config.feature_dim == config.feature_dim
