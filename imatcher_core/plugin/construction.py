"""Patch every model of an adapter's target classes right after it is built (the hook of ``imatcher run``).

::

    with patch_on_construction(imatcher_dcp, "imatcher", k=12) as hook:
        net = DCP(feature_model=DGCNN())        # patched as if imatcher_dcp.patch(net, "imatcher", k=12) followed
    hook.instances                              # [net]: the live models it patched

The targets are the adapter's data, :attr:`Adapter.construction_targets`, as ``"module:QualName"``
strings (``"learning3d.models.dcp:DCP"``). What is hooked, and nothing else:

* the ``__init__`` of each target class, and of each subclass of one that defines its own
  ``__init__`` (those existing when the target is hooked, and those created later, found by a
  ``__init_subclass__`` set on the target class), is wrapped; the wrapper calls the original and,
  when it was the **outermost** hooked ``__init__`` running in this thread, patches the new
  instance with ``adapter.patch(instance, matcher, **options)``. So a subclass instance is
  patched once, after its own ``__init__`` has finished (yewzijian's ``RPMNetEarlyFusion`` builds
  its feature extractor after ``RPMNet.__init__`` returns), and a target built *inside* another
  target's construction is not patched: it is part of that model, which the adapter patches as a
  whole (patching both would put two matchers in one model). A constructor that raises patches nothing.
* a target module imported later is found by a finder on ``sys.meta_path`` that hooks the class
  once the module has run (and again after a reload or a fresh import); a module already in
  ``sys.modules`` is hooked at once. A module of that name without the class (another project's
  ``model.py``) is left alone.

:meth:`ConstructionHook.remove` (the end of the ``with``) undoes all of it: the original
``__init__`` / ``__init_subclass__`` back, the finder gone. The models it patched stay patched
(``adapter.unpatch(net)`` gives the original back). Patching happens after construction, so a
``DataParallel`` / ``DistributedDataParallel`` built around the model later holds the patched module.

Limits: an instance built by the target's own module while it is first imported, or in a process
started with multiprocessing's ``spawn`` (which re-runs the script without the hook), is not
patched; ``torchrun`` runs the whole ``imatcher run`` command per rank, so every rank is hooked.
"""

from __future__ import annotations

import functools
import importlib.machinery
import sys
import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType, TracebackType
from typing import Any

from torch import nn

from .adapter import Adapter
from .kit import check_choice

__all__ = ["ConstructionHook", "parse_target", "patch_on_construction"]

_ACTIVE: list[ConstructionHook] = []  # installed hooks, for the overlap check
_MARK = "_imatcher_construction_hook"  # attribute of the wrappers: the hook that made them


@dataclass(frozen=True)
class _Target:
    module: str
    qualname: str

    def __str__(self) -> str:
        return f"{self.module}:{self.qualname}"


def parse_target(text: str) -> tuple[str, str]:
    """Split a construction target ``"pkg.module:Class"`` (``Outer.Inner`` allowed) into module and qualname.

    Raises:
        ValueError: not of the form ``module:QualName``.
    """
    module, sep, qualname = text.partition(":") if isinstance(text, str) else ("", "", "")
    names = [*module.split("."), *qualname.split(".")]
    if not sep or not all(n.isidentifier() for n in names):
        raise ValueError(f"construction target {text!r} is not of the form 'package.module:ClassName'")
    return module, qualname


def _check_matcher_values(name: str, options: dict[str, Any]) -> None:
    """Build an iMatcher from the options that are :class:`IMatcherConfig` fields, on the meta device (no memory).

    ``k=0``, ``k="abc"``, ``feature_dim=30`` then fail before the script runs, with one line naming the option.
    """
    import torch

    from ..matcher import IMatcher, IMatcherConfig
    from .kit import CONFIG_FIELDS

    given = {k: v for k, v in options.items() if k in CONFIG_FIELDS}
    base = options.get("config")
    try:
        config = base.replace(**given) if isinstance(base, IMatcherConfig) else IMatcherConfig(**given)
        with torch.device("meta"):
            IMatcher(config)
    except (TypeError, ValueError) as err:
        shown = ", ".join(f"{k}={v!r}" for k, v in given.items())
        raise ValueError(f"{name}: invalid matcher option(s) {shown}: {err}") from None


def _resolve_adapter(adapter: Adapter | ModuleType) -> Adapter:
    found = adapter if isinstance(adapter, Adapter) else getattr(adapter, "ADAPTER", None)
    if not isinstance(found, Adapter):
        raise TypeError(f"adapter must be an imatcher_core.plugin.Adapter or a module with ADAPTER, got {adapter!r}")
    return found


class ConstructionHook:
    """The construction hook of one adapter, matcher and options (see the module docstring).

    Made and installed by :func:`patch_on_construction`; a context manager that removes itself.

    Attributes:
        adapter: the adapter whose :attr:`~Adapter.construction_targets` are hooked.
        matcher: the matcher each new model is patched with.
        options: the adapter's patch options.
    """

    def __init__(self, adapter: Adapter | ModuleType, matcher: str = "imatcher", *,
                 log: Callable[[str], None] | None = None, **options: Any) -> None:  # fmt: skip
        self.adapter = _resolve_adapter(adapter)
        check_choice("matcher", matcher, self.adapter.matchers, f" for {self.adapter.name}")
        if not self.adapter.construction_targets:
            raise ValueError(f"{self.adapter.name} declares no construction_targets")
        self.adapter.options(None, matcher, **options)  # unknown or bad options fail now, not at the first model
        if matcher == "imatcher" and self.adapter.matcher_options:
            _check_matcher_values(self.adapter.name, options)
        self.matcher, self.options, self._log = matcher, dict(options), log
        self._targets = tuple(_Target(*parse_target(t)) for t in self.adapter.construction_targets)
        self._modules = frozenset(t.module for t in self._targets)
        self._local = threading.local()  # .depth: hooked __init__ calls running in this thread
        self._lock = threading.RLock()
        self._wrapped: dict[type, tuple[Callable[..., None], Callable[..., None] | None]] = {}  # cls -> (wrapper, own)
        self._subclass_hooks: dict[type, tuple[classmethod, Any]] = {}  # target -> (our hook, its own or None)
        self._patched: list[weakref.ref[nn.Module]] = []
        #: ``module.Class`` of every model patched, in order (also those no longer alive)
        self.patched_classes: list[str] = []
        #: ``(module.Class, error)`` of every model whose patch raised (the error propagates from its constructor)
        self.patch_failures: list[tuple[str, BaseException]] = []
        self._finder = _TargetFinder(self)
        self.active = False

    # -- life cycle

    def install(self) -> ConstructionHook:
        """Hook the targets already imported and watch for the others; returns ``self``.

        Raises:
            RuntimeError: another installed hook has one of these targets.
        """
        with self._lock:
            if self.active:
                return self
            mine = set(self._targets)
            for other in _ACTIVE:
                shared = mine & set(other._targets)
                if shared:
                    raise RuntimeError(f"{', '.join(map(str, sorted(shared, key=str)))} already hooked by "
                                       f"{other.adapter.name}'s construction hook; remove that one first")  # fmt: skip
            self.active = True
            _ACTIVE.append(self)
            sys.meta_path.insert(0, self._finder)
            for name in sorted(self._modules):
                module = sys.modules.get(name)
                if module is not None:
                    self._module_executed(module)
        return self

    def remove(self) -> None:
        """Undo the hook: original ``__init__`` / ``__init_subclass__`` back, the import finder removed.

        The models already patched stay patched. Removing twice is a no-op.
        """
        with self._lock:
            if not self.active:
                return
            self.active = False
            _ACTIVE.remove(self)
            if self._finder in sys.meta_path:
                sys.meta_path.remove(self._finder)
            for cls, (wrapper, own) in self._wrapped.items():
                if cls.__dict__.get("__init__") is wrapper:  # unless someone replaced it since
                    if own is None:
                        delattr(cls, "__init__")
                    else:
                        cls.__init__ = own
            for cls, (hook, own) in self._subclass_hooks.items():
                if cls.__dict__.get("__init_subclass__") is hook:
                    if own is None:
                        delattr(cls, "__init_subclass__")
                    else:
                        cls.__init_subclass__ = own
            self._wrapped.clear()
            self._subclass_hooks.clear()

    def __enter__(self) -> ConstructionHook:
        return self.install()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:  # fmt: skip
        self.remove()

    @property
    def instances(self) -> list[nn.Module]:
        """The models this hook has patched that are still alive, in construction order."""
        return [m for m in (ref() for ref in self._patched) if m is not None]

    @property
    def hooked_classes(self) -> list[type]:
        """The classes whose ``__init__`` is wrapped now (targets and subclasses with their own ``__init__``)."""
        return list(self._wrapped)

    # -- hooking classes

    def _module_executed(self, module: ModuleType) -> None:
        """Hook the targets that ``module`` (just imported, or already there at install) defines."""
        with self._lock:
            if not self.active:
                return
            for target in self._targets:
                if target.module != module.__name__:
                    continue
                obj: Any = module
                for part in target.qualname.split("."):
                    obj = getattr(obj, part, None)
                if isinstance(obj, type):
                    self._hook_target(obj)

    def _hook_target(self, cls: type) -> None:
        self._wrap(cls, force=True)
        stack = list(cls.__subclasses__())
        while stack:
            sub = stack.pop()
            self._wrap(sub)
            stack.extend(sub.__subclasses__())
        if cls not in self._subclass_hooks:
            own = cls.__dict__.get("__init_subclass__")
            hook = classmethod(functools.partial(_on_subclass, weakref.ref(self), cls, own))
            self._subclass_hooks[cls] = (hook, own)
            cls.__init_subclass__ = hook

    def _wrap(self, cls: type, force: bool = False) -> None:
        """Wrap ``cls.__init__`` (its own; a target without one gets a wrapper of the inherited one)."""
        own = cls.__dict__.get("__init__")
        if cls in self._wrapped or (own is None and not force):
            return
        if own is not None and getattr(own, _MARK, None) is not None:
            return  # already wrapped (by this hook under another target path, or by another hook)
        self._wrapped[cls] = (self._make_wrapper(own if own is not None else cls.__init__), own)
        cls.__init__ = self._wrapped[cls][0]

    def _make_wrapper(self, original: Callable[..., None]) -> Callable[..., None]:
        hook_ref = weakref.ref(self)

        @functools.wraps(original)
        def __init__(obj: Any, *args: Any, **kwargs: Any) -> None:
            hook = hook_ref()
            if hook is None:
                original(obj, *args, **kwargs)
                return
            depth = getattr(hook._local, "depth", 0)
            hook._local.depth = depth + 1
            try:
                original(obj, *args, **kwargs)
            finally:
                hook._local.depth = depth
            if depth == 0 and hook.active:
                hook._constructed(obj)

        setattr(__init__, _MARK, hook_ref)
        return __init__

    def _constructed(self, model: nn.Module) -> None:
        cls = type(model)
        try:
            self.adapter.patch(model, self.matcher, **self.options)
        except Exception as err:
            self.patch_failures.append((f"{cls.__module__}.{cls.__qualname__}", err))
            note = getattr(err, "add_note", None)
            if note is not None and isinstance(err, (TypeError, ValueError)):
                note(f"(raised by {self.adapter.name}'s construction hook patching the "
                     f"{cls.__module__}.{cls.__qualname__} just built, matcher={self.matcher!r})")  # fmt: skip
            raise
        self._patched.append(weakref.ref(model))
        self.patched_classes.append(f"{cls.__module__}.{cls.__qualname__}")
        if self._log is not None:
            shown = "".join(f", {k}={v!r}" for k, v in self.options.items())
            self._log(f"imatcher: patched {cls.__module__}.{cls.__qualname__} with {self.adapter.name}, "
                      f"matcher={self.matcher!r}{shown}")  # fmt: skip


def _on_subclass(hook_ref: weakref.ref[ConstructionHook], target: type, own: Any, sub: type, **kwargs: Any) -> None:
    """``__init_subclass__`` of a hooked target: the target's own behaviour, then wrap the new subclass."""
    if own is not None:
        own.__get__(None, sub)(**kwargs)
    else:
        super(target, sub).__init_subclass__(**kwargs)
    hook = hook_ref()
    if hook is not None and hook.active:
        with hook._lock:
            hook._wrap(sub)


class _HookedLoader:
    """A module's own loader, which tells the hook once the module has run (everything else delegated)."""

    def __init__(self, loader: Any, hook: ConstructionHook) -> None:
        self._loader, self._hook = loader, weakref.ref(hook)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType | None:
        return self._loader.create_module(spec)

    def exec_module(self, module: ModuleType) -> None:
        self._loader.exec_module(module)
        hook = self._hook()
        if hook is not None:
            hook._module_executed(module)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._loader, name)


class _TargetFinder:
    """On ``sys.meta_path``: the spec of a target module, from the other finders, with a :class:`_HookedLoader`."""

    def __init__(self, hook: ConstructionHook) -> None:
        self._hook = hook
        self._busy = threading.local()

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> importlib.machinery.ModuleSpec | None:
        if fullname not in self._hook._modules or fullname in getattr(self._busy, "names", ()):
            return None
        self._busy.names = {*getattr(self._busy, "names", ()), fullname}
        try:
            for finder in list(sys.meta_path):
                find = getattr(finder, "find_spec", None)
                if finder is self or find is None:
                    continue
                spec = find(fullname, path, target)
                if spec is not None:
                    break
            else:
                return None
        finally:
            self._busy.names = self._busy.names - {fullname}
        if spec.loader is not None and hasattr(spec.loader, "exec_module"):
            spec.loader = _HookedLoader(spec.loader, self._hook)
        return spec

    def invalidate_caches(self) -> None:
        """Nothing cached here."""


def patch_on_construction(adapter: Adapter | ModuleType, matcher: str = "imatcher", *,
                          log: Callable[[str], None] | None = None, **options: Any) -> ConstructionHook:  # fmt: skip
    """Patch every model of ``adapter``'s construction targets built from now on, until the hook is removed.

    Args:
        adapter: an :class:`Adapter` or an adapter module (its ``ADAPTER``), e.g. ``imatcher_dcp``.
        matcher: one of the adapter's matchers.
        log: called with one line per patched model (``imatcher run`` prints it on stderr).
        **options: the adapter's patch options (``k=12``, ``feature_dim=...``); checked now.

    Returns:
        The installed :class:`ConstructionHook`: use it as a context manager, or call ``remove()``.

    Raises:
        ValueError: unknown matcher, bad options, or an adapter without construction targets.
        TypeError: unknown option, or ``adapter`` is not an adapter.
        RuntimeError: another installed hook has one of the same targets.
    """
    return ConstructionHook(adapter, matcher, log=log, **options).install()
