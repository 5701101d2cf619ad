"""Policy folders: save/load round trip, and one-line PolicyErrors for missing, corrupt or mismatched files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lfscan_cli.errors import PolicyError
from lfscan_cli.rl.features import extra_vec_size
from lfscan_cli.rl.network import ActorCritic, NetworkConfig
from lfscan_cli.rl.policy import load_policy, save_policy
from tests.rl.conftest import tiny_env_config


def _model(env_config, net=None):
    from lfscan_cli.rl.policy import expected_obs_shapes

    shapes = expected_obs_shapes(env_config)
    net = net or NetworkConfig(hidden=16)
    return ActorCritic(shapes["map"], shapes["vec"][0] + extra_vec_size(net.lookahead), net)


@pytest.fixture
def policy_dir(tmp_path):
    cfg = tiny_env_config()
    torch.manual_seed(0)
    model = _model(cfg)
    save_policy(tmp_path / "pol", model, cfg, NetworkConfig(hidden=16), trained={"episodes": 1})
    return tmp_path / "pol", model, cfg


def test_round_trip_same_actions(policy_dir) -> None:
    from lfscan_cli.env import BatchedScanEnv

    folder, model, cfg = policy_dir
    pol = load_policy(folder)
    assert pol.env_config == cfg
    env = BatchedScanEnv(cfg, 4, 3)
    obs = env.reset(seed=3)
    a = pol.act(obs, env.state)
    assert a.shape == (4,) and a.dtype == np.int64
    from lfscan_cli.env import valid_action_mask
    from lfscan_cli.rl.features import policy_vec

    vec = policy_vec(obs["vec"], env.state, cfg, True)
    with torch.no_grad():
        logits, _ = model(torch.from_numpy(obs["map"]).float(), torch.from_numpy(vec))
    logits[~torch.from_numpy(valid_action_mask(env.state, cfg))] = -torch.inf
    np.testing.assert_array_equal(a, logits.argmax(-1).numpy())
    for k, v in model.state_dict().items():
        torch.testing.assert_close(pol.model.state_dict()[k], v)


def test_missing_files(policy_dir, tmp_path) -> None:
    folder, _, _ = policy_dir
    with pytest.raises(PolicyError, match="not found"):
        load_policy(tmp_path / "nope")
    (folder / "policy.safetensors").unlink()
    with pytest.raises(PolicyError, match="policy.safetensors is missing"):
        load_policy(folder)


def test_corrupt_weights(policy_dir) -> None:
    folder, _, _ = policy_dir
    data = (folder / "policy.safetensors").read_bytes()
    (folder / "policy.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(PolicyError, match="not a readable safetensors"):
        load_policy(folder)
    (folder / "policy.safetensors").write_bytes(b"\x80\x04\x95 pickle, not safetensors")
    with pytest.raises(PolicyError, match="not a readable safetensors"):
        load_policy(folder)


def test_corrupt_json(policy_dir) -> None:
    folder, _, _ = policy_dir
    (folder / "policy.json").write_text("{not json")
    with pytest.raises(PolicyError, match="not valid JSON"):
        load_policy(folder)


def test_weights_do_not_match_network_config(policy_dir) -> None:
    folder, _, cfg = policy_dir
    meta = json.loads((folder / "policy.json").read_text())
    meta["network_config"]["hidden"] = 32
    (folder / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match="has shape"):
        load_policy(folder)
    meta["network_config"]["hidden"] = 16
    meta["network_config"]["depth"] = 3
    (folder / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match="does not match its network config"):
        load_policy(folder)


def test_obs_shapes_do_not_match_env_config(policy_dir) -> None:
    folder, _, _ = policy_dir
    meta = json.loads((folder / "policy.json").read_text())
    meta["obs_shapes"]["map"][1] += 2
    (folder / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match="observation shapes"):
        load_policy(folder)


def test_bad_env_config_and_version(policy_dir) -> None:
    folder, _, _ = policy_dir
    meta = json.loads((folder / "policy.json").read_text())
    meta["env_config"]["no_such_key"] = 1
    (folder / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match="invalid config"):
        load_policy(folder)
    meta["format_version"] = 99
    (folder / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match="format_version"):
        load_policy(folder)


def test_nan_weights_rejected(policy_dir) -> None:
    from safetensors.torch import load_file, save_file

    folder, _, _ = policy_dir
    t = load_file(str(folder / "policy.safetensors"))
    k = next(iter(t))
    t[k] = torch.full_like(t[k], float("nan"))
    save_file(t, str(folder / "policy.safetensors"))
    with pytest.raises(PolicyError, match="NaN"):
        load_policy(folder)


def test_cli_eval_bad_policy_is_one_line(run_cli, policy_dir) -> None:
    folder, _, _ = policy_dir
    (folder / "policy.json").write_text("[]")
    r = run_cli("eval", str(folder), "--episodes", "2")
    assert r.code == 1
    assert r.err.startswith("lfscan: error:") and len(r.err.strip().splitlines()) == 1


def test_weights_of_another_dtype_are_refused(policy_dir) -> None:
    from safetensors.torch import load_file, save_file

    folder, _, _ = policy_dir
    tensors = load_file(str(folder / "policy.safetensors"))
    # The same bytes read as int32 (what flew with exit 0 before): refused by name and dtype.
    save_file({k: v.view(torch.int32) for k, v in tensors.items()}, str(folder / "policy.safetensors"))
    with pytest.raises(PolicyError, match=r"is int32, the network needs float32") as e:
        load_policy(folder)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("depth", 1_000_000, "network_config.depth must be an integer in [1, 16]"),
        ("hidden", 30_000, "network_config.hidden must be an integer in [1, 4096]"),
        ("return_shield_steps", float("nan"), "return_shield_steps must be a finite number"),
    ],
)
def test_absurd_network_sizes_are_refused_before_allocating(policy_dir, key, value, needle) -> None:
    folder, _, _ = policy_dir
    meta = json.loads((folder / "policy.json").read_text())
    meta["network_config"][key] = value
    (folder / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        load_policy(folder)


@pytest.mark.parametrize(
    ("table", "key", "value"),
    [("env_config", "r_scan", float("nan")), ("env_config", "leader_horizontal_frac_per_vox", float("inf"))],
)
def test_non_finite_env_values_in_a_policy_are_refused(policy_dir, table, key, value) -> None:
    folder, _, _ = policy_dir
    meta = json.loads((folder / "policy.json").read_text())
    meta[table][key] = value
    (folder / "policy.json").write_text(json.dumps(meta))  # Python writes NaN / Infinity
    with pytest.raises(PolicyError, match=f"{key} must be a finite number"):
        load_policy(folder)


def test_deeply_nested_policy_json_is_one_line(policy_dir) -> None:
    folder, _, _ = policy_dir
    (folder / "policy.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(PolicyError, match="nests too deeply"):
        load_policy(folder)
