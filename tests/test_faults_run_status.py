"""``imatcher run`` says what happened: a script's crash or exit status, a failed patch, nothing patched."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from imatcher_core.experiments import cli
from imatcher_core.experiments.run import NOTHING_PATCHED, PATCH_FAILED

BUILDS_DCP = """
from learning3d.models import DCP, DGCNN
net = DCP(feature_model=DGCNN(emb_dims=16))
print("built")
"""


def _script(tmp_path: Path, body: str) -> str:
    path = tmp_path / "script.py"
    path.write_text(textwrap.dedent(body))
    return str(path)


def _run(script: str, *extra: str) -> int:
    return cli.main(["run", "--adapter", "dcp", *extra, "--", script])


def _last_line(capsys) -> tuple[str, str]:
    err = capsys.readouterr().err
    return err, err.strip().splitlines()[-1]


def test_a_script_that_crashes_before_building_a_model_gets_its_status_and_traceback(tmp_path, capsys):
    status = _run(_script(tmp_path, "import sys\nraise RuntimeError('the data folder is missing')\n"))
    err, last = _last_line(capsys)
    assert status == 1
    assert "Traceback" in err and "RuntimeError: the data folder is missing" in err
    assert last == ("imatcher run: the script crashed (exit status 1; its traceback above) before building a model "
                    "that imatcher_dcp patches")  # fmt: skip
    assert "built no model" not in err and "--adapter" not in last


def test_a_script_exit_status_is_its_own_and_not_nothing_patched(tmp_path, capsys):
    assert _run(_script(tmp_path, "import sys\nsys.exit(3)\n")) == 3
    assert _last_line(capsys)[1] == "imatcher run: the script exited with status 3 before building a model that " \
                                    "imatcher_dcp patches"
    assert _run(_script(tmp_path, "print('no model')\n")) == NOTHING_PATCHED != 3
    assert "error: the script built no model that imatcher_dcp patches" in _last_line(capsys)[1]


def test_a_patch_that_raises_is_reported_as_patch_failed_with_its_cause(tmp_path, capsys, monkeypatch):
    pytest.importorskip("learning3d")
    from imatcher_core.plugin.adapter import Adapter

    def broken(self, model, matcher="imatcher", **options):
        raise RuntimeError("out of memory while building the matcher")

    monkeypatch.setattr(Adapter, "patch", broken)
    status = _run(_script(tmp_path, BUILDS_DCP))
    err, last = _last_line(capsys)
    assert status == PATCH_FAILED and "RuntimeError: out of memory while building the matcher" in err
    assert last.startswith("imatcher run: error: patch failed: imatcher_dcp raised patching the "
                           "learning3d.models.dcp.DCP the script built (RuntimeError: out of memory")  # fmt: skip
    assert last.endswith("the script crashed (exit status 1; its traceback above)") and "built no model" not in err


def test_a_script_that_crashes_after_its_model_was_patched_says_both(tmp_path, capsys):
    pytest.importorskip("learning3d")
    status = _run(_script(tmp_path, BUILDS_DCP + "raise ValueError('bad batch')\n"), "--k", "4", "--d", "16")
    err, last = _last_line(capsys)
    assert status == 1 and "ValueError: bad batch" in err
    assert last.startswith("imatcher run: patched 1 model(s) with imatcher_dcp")
    assert last.endswith("; the script crashed (exit status 1; its traceback above)")


def test_the_statuses_are_in_the_help(capsys):
    with pytest.raises(SystemExit):
        cli.main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"{PATCH_FAILED} when patching a model it built raised" in text and f"{NOTHING_PATCHED} when it" in text
