"""The construction hook (imatcher_core.plugin.construction) and the script runner behind ``imatcher run``.

A toy adapter (a real :class:`Adapter`, real per-instance patching) whose target class lives in a
module the tests write into ``tmp_path``, so that each test imports it afresh (or not at all).
"""

from __future__ import annotations

import importlib
import sys
import textwrap
import threading
import types
from pathlib import Path

import pytest
import torch
from torch import nn

from imatcher_core.experiments import cli, registry
from imatcher_core.experiments.run import patch_options, run_script
from imatcher_core.plugin import Adapter, PatchPlan, get_patch, is_patched
from imatcher_core.plugin.construction import ConstructionHook, parse_target, patch_on_construction

TOY_MODULE = """
import torch
from torch import nn

class Net(nn.Module):
    def __init__(self, width=4, fail=False):
        super().__init__()
        self.lin = nn.Linear(3, width)
        if fail:
            raise RuntimeError("constructor failed")

    def forward(self, x):
        return self.lin(x)

class Sub(Net):                      # builds more after Net.__init__: the patch must come after
    def __init__(self):
        super().__init__(width=5)
        self.extra = nn.Linear(5, 1)

class Plain(Net):                    # no __init__ of its own
    pass

class Outer(Net):                    # a target built inside another target's construction
    def __init__(self):
        super().__init__()
        self.inner = Net()

class Unrelated(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 4)
"""


def _detect(root: nn.Module) -> None:
    if not isinstance(getattr(root, "lin", None), nn.Linear):
        raise TypeError(f"{type(root).__name__} is not a toy Net")


def _options(root: nn.Module | None, matcher: str, *, k: int = 2, feature_dim: int = 3) -> dict:
    return {"k": k, "feature_dim": feature_dim}


def _forward(self: nn.Module, x: torch.Tensor) -> torch.Tensor:
    return super(type(self), self).forward(x) + 1.0


def _build(root: nn.Module, options: dict, imatcher: nn.Module | None) -> PatchPlan:
    child = nn.Linear(options["k"], options["feature_dim"])
    return PatchPlan([(root, {"forward": _forward}, {"imatcher": child})], {"children_at_patch": list(root._modules)})


@pytest.fixture
def toy(tmp_path, request):
    """(adapter, module name, folder): the toy module ``toymod_<test>`` written but not imported."""
    name = "toymod_" + "".join(c if c.isalnum() else "_" for c in request.node.name)
    (tmp_path / f"{name}.py").write_text(TOY_MODULE)
    adapter = Adapter(tag="toy", matchers=("imatcher", "sinkhorn"), detect=_detect, options=_options, build=_build,
                      construction_targets=(f"{name}:Net",))
    sys.path.insert(0, str(tmp_path))
    try:
        yield adapter, name, tmp_path
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop(name, None)


def _children_at_patch(model: nn.Module) -> list[str]:
    return get_patch(model).state["children_at_patch"]


def test_module_already_imported_is_hooked_at_once_and_unrelated_classes_untouched(toy):
    adapter, name, _ = toy
    mod = importlib.import_module(name)
    original_init, unrelated_init = mod.Net.__init__, mod.Unrelated.__init__
    with patch_on_construction(adapter, "imatcher", k=4) as hook:
        net = mod.Net()
        other = mod.Unrelated()
        assert mod.Unrelated.__init__ is unrelated_init and mod.Net.__init__ is not original_init
    assert is_patched(net) and get_patch(net).options == {"matcher": "imatcher", "k": 4, "feature_dim": 3}
    assert net.imatcher.in_features == 4 and "imatcher.weight" in net.state_dict()
    x = torch.rand(2, 3)
    torch.testing.assert_close(net(x), net.lin(x) + 1.0)
    assert not is_patched(other) and type(other) is mod.Unrelated
    assert hook.instances == [net]


def test_module_imported_after_the_hook_started(toy):
    adapter, name, _ = toy
    assert name not in sys.modules
    with patch_on_construction(adapter) as hook:
        mod = importlib.import_module(name)  # found by the hook's sys.meta_path finder
        assert isinstance(mod.__loader__.get_source(name), str)  # the module's own loader behind the hook
        net = mod.Net()
        assert is_patched(net)
        sys.modules.pop(name)  # imported afresh (a new class): hooked again
        fresh = importlib.import_module(name)
        kept = [fresh.Net()]
        assert fresh.Net is not mod.Net and is_patched(kept[0])
        importlib.reload(fresh)
        kept.append(fresh.Net())
        assert is_patched(kept[1])
    assert hook.instances == [net, *kept]  # the live ones (weak references)


def test_several_instances_each_get_their_own_matcher(toy):
    adapter, name, _ = toy
    mod = importlib.import_module(name)
    with patch_on_construction(adapter) as hook:
        nets = [mod.Net() for _ in range(3)]

        def build_in_function():
            return mod.Net()

        nets.append(build_in_function())
        built = []
        thread = threading.Thread(target=lambda: built.append(mod.Net()))
        thread.start()
        thread.join()
        nets += built
    assert all(is_patched(n) for n in nets) and hook.instances == nets
    assert len({id(n.imatcher) for n in nets}) == 5


def test_subclass_is_patched_once_after_its_own_init(toy):
    adapter, name, _ = toy
    mod = importlib.import_module(name)
    calls = []
    original = adapter.patch

    with patch_on_construction(adapter) as hook:
        object.__setattr__(adapter, "patch", lambda model, *a, **k: (calls.append(model), original(model, *a, **k)))
        try:
            sub, plain = mod.Sub(), mod.Plain()

            class Later(mod.Net):  # created after the hook was installed (found by __init_subclass__)
                def __init__(self):
                    super().__init__()
                    self.late = nn.Linear(4, 4)

            later = Later()
            assert Later in hook.hooked_classes and mod.Sub in hook.hooked_classes
        finally:
            object.__delattr__(adapter, "patch")
    assert calls == [sub, plain, later]  # once each
    assert "extra" in _children_at_patch(sub) and "late" in _children_at_patch(later)
    assert type(sub).__mro__[1] is mod.Sub and is_patched(plain)
    assert not hasattr(Later.__dict__["__init__"], "_imatcher_construction_hook")  # unwrapped again


def test_target_built_inside_a_target_is_part_of_it(toy):
    adapter, name, _ = toy
    mod = importlib.import_module(name)
    with patch_on_construction(adapter) as hook:
        outer = mod.Outer()
    assert is_patched(outer) and not is_patched(outer.inner) and hook.instances == [outer]


def test_data_parallel_wraps_the_patched_module(toy):
    adapter, name, _ = toy
    mod = importlib.import_module(name)
    with patch_on_construction(adapter):
        net = mod.Net()
    wrapped = nn.DataParallel(net)
    x = torch.rand(2, 3)
    torch.testing.assert_close(wrapped(x), net.lin(x) + 1.0)
    assert "module.imatcher.weight" in wrapped.state_dict() and adapter.is_patched(wrapped)


def test_failed_constructor_patches_nothing_and_leaves_the_hook_working(toy):
    adapter, name, _ = toy
    mod = importlib.import_module(name)
    with patch_on_construction(adapter) as hook:
        with pytest.raises(RuntimeError, match="constructor failed"):
            mod.Net(fail=True)
        assert hook.instances == []
        assert is_patched(mod.Net())  # the depth counter was reset


def test_remove_undoes_everything_and_patched_models_stay_patched(toy):
    adapter, name, _ = toy
    mod = importlib.import_module(name)
    inits = {c: c.__dict__.get("__init__") for c in (mod.Net, mod.Sub, mod.Plain, mod.Outer)}
    meta_path = list(sys.meta_path)
    hook = patch_on_construction(adapter)
    net = mod.Net()
    assert len(sys.meta_path) == len(meta_path) + 1 and "__init_subclass__" in mod.Net.__dict__
    hook.remove()
    hook.remove()  # a no-op
    assert {c: c.__dict__.get("__init__") for c in inits} == inits
    assert "__init_subclass__" not in mod.Net.__dict__ and sys.meta_path == meta_path
    assert is_patched(net) and not is_patched(mod.Net()) and not is_patched(mod.Sub())
    with patch_on_construction(adapter):  # installable again
        assert is_patched(mod.Net())


def test_a_target_without_its_own_init_gets_it_back_removed(toy, tmp_path):
    adapter, name, _ = toy
    (tmp_path / f"{name}_bare.py").write_text("from torch import nn\nclass Bare(nn.Linear):\n    lin = None\n")
    bare = Adapter(tag="toy", matchers=("imatcher",), detect=lambda r: None, options=_options, build=_build,
                   construction_targets=(f"{name}_bare:Bare",))
    mod = importlib.import_module(f"{name}_bare")
    try:
        with patch_on_construction(bare):
            assert "__init__" in mod.Bare.__dict__
            assert is_patched(mod.Bare(3, 3))
        assert "__init__" not in mod.Bare.__dict__ and not is_patched(mod.Bare(3, 3))
    finally:
        sys.modules.pop(f"{name}_bare")


def test_errors_up_front_and_at_construction(toy):
    adapter, name, _ = toy
    mod = importlib.import_module(name)
    with pytest.raises(ValueError, match="unknown matcher 'softmax'"):
        patch_on_construction(adapter, "softmax")
    with pytest.raises(TypeError, match="bogus"):
        patch_on_construction(adapter, bogus=1)
    with pytest.raises(TypeError, match="Adapter"):
        patch_on_construction(object())
    with pytest.raises(ValueError, match="no construction_targets"):
        patch_on_construction(Adapter(tag="x", matchers=("imatcher",), detect=_detect, options=_options,
                                      build=_build))  # fmt: skip
    with pytest.raises(ValueError, match=r"package\.module:ClassName"):
        parse_target("no_colon")
    assert parse_target("a.b:C.D") == ("a.b", "C.D")
    assert sys.modules[name].Net is mod.Net
    with patch_on_construction(adapter):
        with pytest.raises(RuntimeError, match="already hooked"):
            patch_on_construction(adapter)
        with pytest.raises(TypeError, match="not a toy Net") as err:  # the adapter's detect refuses it
            type("Broken", (mod.Net,), {"__init__": lambda self: nn.Module.__init__(self)})()
    if sys.version_info >= (3, 11):
        assert any("construction hook" in note for note in err.value.__notes__)


def test_a_hook_of_an_adapter_module(toy):
    adapter, name, _ = toy
    module = types.ModuleType("toy_adapter_module")
    module.ADAPTER = adapter
    mod = importlib.import_module(name)
    with ConstructionHook(module, "sinkhorn"):
        assert get_patch(mod.Net()).options["matcher"] == "sinkhorn"


# ---------------------------------------------------------------------------------------------
# run_script: a script as `python SCRIPT ARGS` runs it


def _script(folder: Path, body: str, name: str = "script.py") -> Path:
    path = folder / name
    path.write_text(textwrap.dedent(body))
    return path


def test_run_script_argv_main_path_and_exit_codes(tmp_path, capsys, monkeypatch):
    out = tmp_path / "seen.txt"
    script = _script(tmp_path, f"""
        import sys
        open({str(out)!r}, "w").write(repr((sys.argv, __name__, sys.path[0], __file__)))
        if sys.argv[1] == "exit":
            sys.exit(int(sys.argv[2]))
        if sys.argv[1] == "message":
            sys.exit("a message")
        if sys.argv[1] == "raise":
            def deep():
                raise ValueError("boom in the script")
            deep()
        if sys.argv[1] == "none":
            raise SystemExit
    """)
    argv, path = list(sys.argv), list(sys.path)
    assert run_script(script, ["ok", "--flag"]) == 0
    assert eval(out.read_text()) == ([str(script), "ok", "--flag"], "__main__", str(tmp_path.resolve()), str(script))
    assert sys.argv == argv and sys.path == path
    assert run_script(script, ["exit", "7"]) == 7
    assert run_script(script, ["exit", "0"]) == 0
    assert run_script(script, ["none"]) == 0
    capsys.readouterr()
    assert run_script(script, ["message"]) == 1
    assert capsys.readouterr().err.strip() == "a message"
    assert run_script(script, ["raise"]) == 1
    err = capsys.readouterr().err
    assert "ValueError: boom in the script" in err and "in deep" in err and str(script) in err
    assert "runpy" not in err and "run.py" not in err
    assert sys.argv == argv and sys.path == path
    assert run_script(script, ["ok"], keep_path=True) == 0 and eval(out.read_text())[2] == str(tmp_path.resolve())
    monkeypatch.chdir(tmp_path)  # a relative script: argv[0] as given, sys.path[0] absolute
    assert run_script("script.py", ["ok"]) == 0
    assert eval(out.read_text()) == (["script.py", "ok"], "__main__", str(tmp_path.resolve()), "script.py")
    with pytest.raises(FileNotFoundError, match="no such file"):
        run_script(tmp_path / "missing.py")


def test_patch_options_of_the_command():
    assert patch_options(12, 64, None, [("preset", "tudl")]) == {"k": 12, "feature_dim": 64, "preset": "tudl"}
    assert patch_options() == {}
    with pytest.raises(ValueError, match="'k' given twice"):
        patch_options(k=3, options=[("k", 4)])


@pytest.fixture
def toy_registered(toy):
    adapter, name, folder = toy
    module = types.ModuleType("toy_adapter_module")
    module.ADAPTER = adapter
    registry.register_adapter("toy", module)
    try:
        yield name, folder
    finally:
        registry.unregister_adapter("toy")


def test_imatcher_run_on_a_toy_script(toy_registered, tmp_path, capsys):
    """Top level, in a function, in a module the script imports later, a subclass, DataParallel; exit code."""
    name, folder = toy_registered
    _script(folder, f"""
        def build():
            from {name} import Net
            return Net()
    """, name="helper_mod.py")
    out = tmp_path / "keys.txt"
    script = _script(folder, f"""
        import sys
        import torch
        import helper_mod                          # from sys.path[0], the script's folder
        from {name} import Net, Sub, Unrelated     # first imported here, after the hook started
        a = Net()
        def make():
            return Sub()
        b, c = make(), helper_mod.build()
        d = torch.nn.DataParallel(Net())
        d(torch.rand(2, 3))
        u = Unrelated()
        lines = [",".join(sorted(m.state_dict())) for m in (a, b, c, d, u)]
        open({str(out)!r}, "w").write("\\n".join(lines))
        sys.exit(int(sys.argv[1]))
    """)
    status = cli.main(["run", "--adapter", "toy", "--k", "5", "--d", "2", "--", str(script), "4"])
    assert status == 4
    a, b, c, d, u = (set(line.split(",")) for line in out.read_text().splitlines())
    assert {"imatcher.weight", "lin.weight"} <= a and {"imatcher.weight", "extra.weight"} <= b
    assert "imatcher.weight" in c and "module.imatcher.weight" in d and u == {"lin.weight", "lin.bias"}
    err = capsys.readouterr().err.splitlines()
    patched = [line for line in err if line.startswith("imatcher: patched")]
    assert len(patched) == 4 and f"{name}.Sub with imatcher_toy" in patched[1] and "k=5, feature_dim=2" in patched[0]
    assert cli.main(["run", "--adapter", "toy", "--quiet", "--", str(script), "0"]) == 0
    assert "imatcher: patched" not in capsys.readouterr().err


def test_imatcher_run_errors(toy_registered, tmp_path, capsys):
    name, folder = toy_registered
    script = _script(folder, "print('never')\n")
    assert cli.main(["run", "--adapter", "toy", "--matcher", "softmax", "--", str(script)]) == 1
    assert "unknown matcher 'softmax'" in capsys.readouterr().err
    assert cli.main(["run", "--adapter", "toy", "-o", "bogus=1", "--", str(script)]) == 1
    assert "bogus" in capsys.readouterr().err
    assert cli.main(["run", "--adapter", "toy", "--", str(tmp_path / "missing.py")]) == 1
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["run", "--adapter", "toy", "-o", "not-a-pair", "--", str(script)])
