"""The adapter registry: entry points, the bundled fallback, user registrations and the trainer protocol."""

from __future__ import annotations

import ast
import importlib.metadata
import sys
import types
from pathlib import Path

import pytest
import torch

from imatcher_core.experiments import registry
from imatcher_core.experiments.cli import build_parser
from imatcher_core.experiments.train import config as train

TRAINER_ATTRS = registry.TRAINER_PROTOCOL


def _fake_adapter(name: str, trainable: bool = True) -> types.ModuleType:
    module = types.ModuleType(name)
    for attr in TRAINER_ATTRS if trainable else ("patch",):
        setattr(module, attr, object())
    return module


@pytest.fixture
def no_entry_points(monkeypatch):
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda **kw: importlib.metadata.EntryPoints(()))


@pytest.fixture
def clean_registrations(monkeypatch):
    monkeypatch.setattr(registry, "_REGISTERED", {})


def _entry_points(monkeypatch, **values: str) -> list[dict]:
    calls: list[dict] = []
    eps = importlib.metadata.EntryPoints(
        importlib.metadata.EntryPoint(name, value, registry.ENTRY_POINT_GROUP) for name, value in values.items()
    )

    def fake(**kw):
        calls.append(kw)
        return eps.select(**kw)

    monkeypatch.setattr(importlib.metadata, "entry_points", fake)
    return calls


def test_bundled_fallback_without_entry_points(no_entry_points, clean_registrations):
    assert registry.adapter_names() == ["dcp", "geotransformer", "logdesc", "rpmnet"]
    assert registry.trainable_adapters() == ["dcp", "geotransformer", "logdesc", "rpmnet"]
    assert registry.get_adapter("dcp").__name__ == "imatcher_dcp"
    assert registry.get_adapter("logdesc").__name__ == "imatcher_logdesc"


def test_entry_points_are_read_and_take_precedence(monkeypatch, clean_registrations):
    fake = _fake_adapter("fake_ep_adapter")
    monkeypatch.setitem(sys.modules, "fake_ep_adapter", fake)
    monkeypatch.setitem(sys.modules, "fake_ep_pkg", types.SimpleNamespace(inner=fake))
    calls = _entry_points(monkeypatch, dcp="fake_ep_adapter", mine="fake_ep_pkg:inner")
    assert registry.get_adapter("dcp") is fake  # the entry point wins over the bundled module name
    assert registry.get_adapter("mine") is fake  # "module:attr" values
    assert "mine" in registry.trainable_adapters()
    assert registry.get_adapter("rpmnet").__name__ == "imatcher_rpmnet"  # no entry point: the fallback
    assert calls and all(kw == {"group": "imatcher.adapters"} for kw in calls)


def test_pyproject_declares_the_bundled_adapters():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    assert project["entry-points"]["imatcher.adapters"] == registry.BUNDLED


def test_register_adapter_module_path_and_file(tmp_path, monkeypatch, no_entry_points, clean_registrations):
    mod = _fake_adapter("user_adapter_obj")
    registry.register_adapter("obj", mod)
    assert registry.get_adapter("obj") is mod

    monkeypatch.setitem(sys.modules, "user_adapter_dotted", _fake_adapter("user_adapter_dotted", trainable=False))
    registry.register_adapter("dotted", "user_adapter_dotted")
    assert registry.get_adapter("dotted") is sys.modules["user_adapter_dotted"]

    file = tmp_path / "user_adapter_file.py"
    file.write_text("".join(f"{attr} = None\n" for attr in TRAINER_ATTRS))
    monkeypatch.delitem(sys.modules, "user_adapter_file", raising=False)
    registry.register_adapter("file", file)
    assert registry.get_adapter("file").__file__ == str(file)

    assert {"obj", "file"} <= set(registry.trainable_adapters())
    assert "dotted" not in registry.trainable_adapters()
    assert "dotted" in registry.adapter_names()
    registry.unregister_adapter("obj")
    assert "obj" not in registry.adapter_names()


def test_register_adapter_rejects_bad_arguments(clean_registrations):
    with pytest.raises(ValueError, match="non-empty"):
        registry.register_adapter("", "x")
    with pytest.raises(ValueError, match="empty module path"):
        registry.register_adapter("x", " ")
    with pytest.raises(TypeError, match="expected a module"):
        registry.register_adapter("x", 3)  # type: ignore[arg-type]


def test_unknown_and_broken_adapters(no_entry_points, clean_registrations):
    with pytest.raises(ValueError, match="unknown adapter 'nope'"):
        registry.get_adapter("nope")
    registry.register_adapter("broken", "no_such_module_for_imatcher_tests")
    assert "broken" not in registry.trainable_adapters()  # an import error leaves it out
    with pytest.raises(ImportError):
        registry.get_adapter("broken")


def test_missing_for_training_names_the_attributes():
    module = _fake_adapter("partial")
    del module.training_loss, module.PRESETS
    assert registry.missing_for_training(module) == ["PRESETS", "training_loss"]
    assert not registry.is_trainable(module)
    assert registry.is_trainable(_fake_adapter("full"))


def test_train_load_adapter_uses_the_registry(no_entry_points, clean_registrations):
    assert train.load_adapter("rpmnet").__name__ == "imatcher_rpmnet"
    registry.register_adapter("half", _fake_adapter("half", trainable=False))
    with pytest.raises(ValueError, match=r"'half' cannot be trained \(it lacks PRESETS, build_model"):
        train.load_adapter("half")
    with pytest.raises(ValueError, match=r"unknown adapter 'nope'; valid adapters: \['dcp', 'geotransformer', "
                       r"'logdesc', 'rpmnet'\]"):  # fmt: skip
        train.load_adapter("nope")
    mine = _fake_adapter("mine")
    registry.register_adapter("mine", mine)
    assert train.load_adapter("mine") is mine


def test_cli_adapter_choices_come_from_the_registry(no_entry_points, clean_registrations):
    registry.register_adapter("mine", _fake_adapter("mine"))
    args = build_parser().parse_args(["train", "--adapter", "mine"])
    assert args.adapter == "mine"
    registry.register_adapter("half", _fake_adapter("half", trainable=False))
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--adapter", "half"])


def test_size_presets_are_the_adapters_own(no_entry_points, clean_registrations):
    """size_presets() gathers each trainable adapter's SIZES (the same objects), user adapters included."""
    sizes = train.size_presets
    dcp, logdesc = registry.get_adapter("dcp"), registry.get_adapter("logdesc")
    assert sizes()["quick"]["dcp"] is dcp.SIZES["quick"] and sizes()["cpu"]["dcp"] is dcp.SIZES["cpu"]
    assert sizes()["quick"]["logdesc"] is logdesc.SIZES["quick"] and "logdesc" not in sizes()["cpu"]
    assert list(sizes()["cpu"]) == ["dcp", "rpmnet", "geotransformer"]
    mine = _fake_adapter("mine")
    mine.SIZES = {"quick": {"train": {"epochs": 1}, "data": {}}, "tiny": {"train": {"epochs": 1}, "data": {}}}
    registry.register_adapter("mine", mine)
    assert sizes()["quick"]["mine"] is mine.SIZES["quick"] and set(sizes()["tiny"]) == {"mine"}
    assert build_parser().parse_args(["train", "--adapter", "mine", "--size", "tiny"]).size == "tiny"
    registry.unregister_adapter("mine")
    assert "tiny" not in sizes() and "mine" not in sizes()["quick"]


def test_warm_imports(monkeypatch):
    assert registry.warm_imports(registry.get_adapter("dcp")) == ("learning3d.models",)
    declared = _fake_adapter("declares")
    declared.WARM_IMPORTS = ["json"]
    assert registry.warm_imports(declared) == ("json",)
    assert registry.warm_imports(_fake_adapter("plain")) == ()


ADAPTER_MODULES = ("imatcher_dcp", "imatcher_rpmnet", "imatcher_geotransformer", "imatcher_logdesc")
CORE = Path(__file__).resolve().parents[1] / "imatcher_core"


def test_core_imports_no_adapter():
    """No module of the core imports an adapter (or learning3d) by an import statement."""
    offenders = []
    for path in CORE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and not node.level:
                names = [node.module or ""]
            offenders += [f"{path.relative_to(CORE)}: {n}" for n in names
                          if n.split(".")[0] in (*ADAPTER_MODULES, "learning3d")]  # fmt: skip
    assert not offenders


def test_runner_names_adapter_modules_only_in_the_registry():
    """In the runner's code (comments aside) only registry.py names the adapters' modules."""
    offenders = []
    for path in (CORE / "experiments").rglob("*.py"):
        if path.name == "registry.py":
            continue
        code = "\n".join(line.split("#", 1)[0] for line in path.read_text().splitlines())
        offenders += [f"{path.name}: {name}" for name in (*ADAPTER_MODULES, '"learning3d') if name in code]
    assert not offenders


def test_a_size_preset_can_differ_per_paper_preset():
    from imatcher_core.experiments.train.command import size_for_preset

    settings = {"train": {"epochs": 5, "model_overrides": {"voxel_size": 0.05, "hidden_dim": 32}},
                "data": {"scene_point_limit": 2000},
                "presets": {"kitti": {"train": {"model_overrides": {"voxel_size": 0.3}, "gap_threshold": 0.6},
                                      "data": {"scene_point_limit": 4000}}}}  # fmt: skip
    kitti = size_for_preset(settings, "kitti")
    assert kitti == {"train": {"epochs": 5, "model_overrides": {"voxel_size": 0.3, "hidden_dim": 32},
                               "gap_threshold": 0.6}, "data": {"scene_point_limit": 4000}}  # fmt: skip
    assert size_for_preset(settings, "3dmatch") == {"train": settings["train"], "data": settings["data"]}
    assert settings["train"]["model_overrides"]["voxel_size"] == 0.05  # not changed in place


def test_adapters_from_the_environment(monkeypatch, no_entry_points, clean_registrations):
    fake = _fake_adapter("fake_env_adapter")
    monkeypatch.setitem(sys.modules, "fake_env_adapter", fake)
    monkeypatch.setenv(registry.ADAPTERS_ENV, " envy = fake_env_adapter , ")
    assert registry.get_adapter("envy") is fake
    assert list(registry.adapter_sources())[-1] == "envy" and "envy" in registry.trainable_adapters()
    assert registry.default_adapter() == next(iter(registry.BUNDLED))  # bundled first, whatever else is known
    monkeypatch.setenv(registry.ADAPTERS_ENV, "envy")
    with pytest.raises(ValueError, match=r"IMATCHER_ADAPTERS: 'envy' is not NAME=MODULE"):
        registry.adapter_names()


def test_the_older_objective_name_still_trains(no_entry_points, clean_registrations):
    from imatcher_core.plugin import trainer

    module = _fake_adapter("older")
    del module.training_loss
    module.gap_loss = object()
    assert registry.is_trainable(module)
    assert trainer.training_loss_of(module) is module.gap_loss
    del module.gap_loss
    with pytest.raises(trainer.TrainerProtocolError, match=r"'older' cannot be trained \(it lacks training_loss;"):
        trainer.training_loss_of(module)


def test_optional_hooks_have_their_defaults():
    from imatcher_core.plugin import trainer

    bare = _fake_adapter("bare")
    assert trainer.hook(bare, "NEEDS_NORMALS") is False and trainer.hook(bare, "pose_loss") is None
    assert registry.warm_imports(bare) == ()
    with pytest.raises(KeyError, match="'NEEDS_NORMAL' is not an optional hook"):
        trainer.hook(bare, "NEEDS_NORMAL")
    # the bundled adapters carry their own rules
    assert trainer.hook(registry.get_adapter("rpmnet"), "NEEDS_NORMALS") is True
    assert trainer.hook(registry.get_adapter("dcp"), "SAME_SIZE_CLOUDS") is True
    assert registry.warm_imports(registry.get_adapter("dcp")) == ("learning3d.models",)


def test_a_pose_loss_weight_needs_a_pose_loss(no_entry_points, clean_registrations):
    from imatcher_core.experiments.train.loop import pose_loss

    registry.register_adapter("nopose", _fake_adapter("nopose"))
    T = torch.eye(4)[None]
    with pytest.raises(ValueError, match="adapter 'nopose' has no pose loss"):
        pose_loss("nopose", T, T, torch.zeros(1, 3, 3))


def test_every_adapter_attribute_the_runner_reads_is_in_the_protocol():
    """Each ``getattr(adapter, "NAME", ...)`` / ``hasattr(adapter, "NAME")`` / ``hook(adapter, "NAME")`` of the runner
    names a required attribute or an optional hook of imatcher_core.plugin.trainer (so the protocol is complete)."""
    from imatcher_core.plugin import trainer

    known = set(trainer.REQUIRED) | set(trainer.OPTIONAL) | set(trainer.LEGACY_NAMES.values()) | {"__name__"}
    read = set()
    for path in (Path(__file__).resolve().parents[1] / "imatcher_core" / "experiments").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                    and node.func.id in ("getattr", "hasattr", "hook") and len(node.args) >= 2
                    and isinstance(node.args[0], ast.Name) and "adapter" in node.args[0].id
                    and isinstance(node.args[1], ast.Constant)):  # fmt: skip
                read.add(node.args[1].value)
    assert read and read <= known, sorted(read - known)
