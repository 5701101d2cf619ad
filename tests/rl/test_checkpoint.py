"""Tampered and damaged checkpoints are one-line TrainErrors that leave the run as it was."""

from __future__ import annotations

import json

import pytest
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from lfscan_cli.errors import TrainError
from lfscan_cli.rl.checkpoint import CHECKPOINT_NAME
from lfscan_cli.rl.run import run_training
from tests.rl.conftest import tiny_train_config


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("ck") / "run"
    cfg = tiny_train_config(env_steps=512)
    run_training(cfg, run)
    return run, cfg


def _rewrite(path, edit_tensors=None, edit_meta=None) -> None:
    raw = path.read_bytes()
    tensors = st_load(raw)
    n = int.from_bytes(raw[:8], "little")
    meta = json.loads(json.loads(raw[8 : 8 + n])["__metadata__"]["lfscan"])
    if edit_tensors:
        edit_tensors(tensors)
    if edit_meta:
        edit_meta(meta)
    path.write_bytes(st_save(tensors, metadata={"lfscan": json.dumps(meta)}))


def _bogus_optim(t):
    t["optim.0.bogus"] = t["optim.0.step"].clone()


def _drop_env_tensor(t):
    del t[next(k for k in t if k.startswith("env."))]


def _cases():
    return [
        ("env_dtypes missing", None, lambda m: m.pop("env_dtypes"), "env_dtypes"),
        ("stray optimizer tensor", _bogus_optim, None, "optim.0.bogus"),
        ("optimizer key listed", None, lambda m: m["optim_state_keys"]["0"].append("bogus"), "optim.0.bogus"),
        ("counters", None, lambda m: m["counters"].update(episodes=-3), "episodes"),
        ("env array missing", _drop_env_tensor, None, "disagree"),
        ("version", None, lambda m: m.update(version=99), "version 99"),
    ]


@pytest.mark.parametrize(("name", "tensors", "meta", "needle"), _cases(), ids=[c[0] for c in _cases()])
def test_tampered_checkpoint_is_one_line(trained_run, tmp_path, name, tensors, meta, needle, run_cli) -> None:
    import shutil

    run, _ = trained_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    _rewrite(copy / CHECKPOINT_NAME, tensors, meta)
    r = run_cli("train", "--resume", copy, "--env-steps", "1024")
    assert r.code == 1, r.err
    lines = r.err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "internal error" not in lines[0]


def test_truncated_checkpoint_is_one_line(trained_run, tmp_path) -> None:
    import shutil

    run, cfg = trained_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    p = copy / CHECKPOINT_NAME
    p.write_bytes(p.read_bytes()[:1000])
    with pytest.raises(TrainError, match="unreadable"):
        run_training(cfg, copy, resume=True)
