"""One rule for finding a baseline's checkout (imatcher_core.plugin.upstream): a path, the environment, the package."""

from __future__ import annotations

import sys

import pytest

from imatcher_core.plugin.upstream import (
    Checkout,
    CheckoutNotFoundError,
    NotACheckoutError,
    checkout_env,
    find_checkout,
)

SPEC = Checkout(name="toyck", project="ToyCk", repository="someone/toyck", markers=("toyck_pkg/core.py", "data/"),
                package="toyck_pkg.core")  # fmt: skip


def _checkout(root):
    (root / "toyck_pkg").mkdir(parents=True)
    (root / "toyck_pkg" / "__init__.py").write_text("")
    (root / "toyck_pkg" / "core.py").write_text("")
    (root / "data").mkdir()
    return root


@pytest.fixture
def clean(monkeypatch):
    monkeypatch.delenv("IMATCHER_TOYCK_SRC", raising=False)
    yield
    for name in [n for n in sys.modules if n.split(".")[0] == "toyck_pkg"]:
        del sys.modules[name]


def test_the_path_then_the_environment_then_the_package(tmp_path, monkeypatch, clean):
    assert checkout_env("toyck") == SPEC.env == "IMATCHER_TOYCK_SRC"
    first, second, third = (_checkout(tmp_path / n) for n in ("a", "b", "c"))
    monkeypatch.syspath_prepend(str(third))
    assert find_checkout(SPEC) == third.resolve()  # the importable package's checkout
    monkeypatch.setenv(SPEC.env, str(second))
    assert find_checkout(SPEC) == second.resolve()  # the environment before the package
    assert find_checkout(SPEC, first) == first.resolve()  # the argument before both


def test_one_set_of_messages(tmp_path, monkeypatch, clean):
    with pytest.raises(CheckoutNotFoundError, match=r"no ToyCk checkout found: pass --upstream-src PATH or set "
                       r"IMATCHER_TOYCK_SRC=<checkout> or put the checkout on PYTHONPATH \(a checkout of "
                       r"someone/toyck with toyck_pkg/core\.py, data/\)"):  # fmt: skip
        find_checkout(SPEC)
    assert issubclass(CheckoutNotFoundError, ValueError) and issubclass(CheckoutNotFoundError, ImportError)
    (tmp_path / "data").mkdir()
    with pytest.raises(NotACheckoutError, match=r"--upstream-src .* is not a ToyCk checkout: no toyck_pkg/core\.py "
                       r"there; pass --upstream-src PATH"):  # fmt: skip
        find_checkout(SPEC, tmp_path)
    monkeypatch.setenv(SPEC.env, str(tmp_path / "nothing"))
    with pytest.raises(NotACheckoutError, match=r"IMATCHER_TOYCK_SRC=.*nothing: .* no toyck_pkg/core\.py, data/"):
        find_checkout(SPEC)
