"""Checkpoints: round trip gives the same outputs; bad files raise CheckpointError naming the file."""

from __future__ import annotations

import dataclasses
import zipfile

import pytest
import torch
from nr3d_export import CHECKPOINT_FORMAT_VERSION, build_policy, get_config, load_checkpoint, save_checkpoint

from nr3d_serve.errors import CheckpointError, ConfigError
from nr3d_serve.spec import intrinsics_from_fov

torch.set_num_threads(1)

SMALL = dict(
    image_size=(32, 32),
    cnn_channels=(16, 16),
    depth_channels=(8, 8),
    hidden_dim=16,
    n_heads=2,
    ff_dim=32,
    enc_layers=1,
    vae_enc_layers=1,
    latent_dim=4,
    chunk_size=4,
    down_dims=(16, 16),
    step_embed_dim=8,
    keypoints=4,
    ddim_steps=2,
    diffusion_steps=10,
)


def _cfg(name: str = "tiny", **kw):
    return get_config(name, **{**SMALL, **kw})


def _inputs(cfg, b: int = 2):
    g = torch.Generator().manual_seed(3)
    h, w = cfg.policy.image_size
    n = len(cfg.policy.cameras)
    images = torch.randint(0, 256, (b, n, h, w, 3), dtype=torch.uint8, generator=g)
    k = torch.from_numpy(intrinsics_from_fov(h, w, 45.0)).expand(b, n, 3, 3).clone()
    return images, k, torch.randn(b, cfg.policy.state_dim, generator=g)


@pytest.mark.parametrize("name", ["tiny", "tiny_diffusion"])
def test_round_trip_gives_the_same_actions(name: str, tmp_path) -> None:
    cfg = _cfg(name)
    stats = {"action": {"mean": [1.0] * 6, "std": [2.0] * 6, "min": [-3.0] * 6, "max": [4.0] * 6}}
    policy = build_policy(cfg.policy, stats)
    # move BatchNorm statistics away from their defaults so the buffers must travel too
    policy.train()
    policy.loss(
        {
            "images": _inputs(cfg)[0],
            "intrinsics": _inputs(cfg)[1],
            "state": _inputs(cfg)[2],
            "actions": torch.randn(2, 4, 6),
            "action_is_pad": torch.zeros(2, 4, dtype=torch.bool),
        }
    )
    policy.eval()
    opt = torch.optim.AdamW(policy.parameters())
    path = tmp_path / "sub" / "ckpt.pt"
    save_checkpoint(
        path, policy, cfg, step=42, optimizer_state=opt.state_dict(), extra={"rng": torch.get_rng_state()}
    )
    assert [p.name for p in path.parent.iterdir()] == ["ckpt.pt"]  # no temporary file left behind
    # the file is plain data: the safe loader reads it
    raw = torch.load(path, weights_only=True)
    assert raw["format_version"] == CHECKPOINT_FORMAT_VERSION
    loaded = load_checkpoint(path)
    assert loaded.step == 42 and loaded.config == cfg and not loaded.policy.training
    assert loaded.optimizer_state is not None and "rng" in loaded.extra
    images, k, state = _inputs(cfg)
    noise = torch.randn(2, 4, 6)
    with torch.no_grad():
        torch.testing.assert_close(loaded.policy(images, k, state, noise), policy(images, k, state, noise))
    torch.optim.AdamW(loaded.policy.parameters()).load_state_dict(loaded.optimizer_state)


def test_a_save_that_fails_midway_keeps_the_previous_checkpoint(tmp_path) -> None:
    """A trainer that crashes while saving (here: an ``extra`` torch cannot serialise) must not have destroyed
    the last good checkpoint by writing over it in place, nor leave a temporary file behind."""
    cfg = _cfg()
    policy = build_policy(cfg.policy)
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, policy, cfg, step=1)
    with pytest.raises(Exception, match=r"pickle|lambda"):
        save_checkpoint(path, policy, cfg, step=2, extra={"callback": lambda: None})
    assert load_checkpoint(path).step == 1
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]


def test_nonfinite_weights_names_nan_and_infinite_tensors() -> None:
    from nr3d_export.checkpoint import nonfinite_weights

    policy = build_policy(_cfg().policy)
    assert nonfinite_weights(policy) == []
    names = [k for k, v in policy.state_dict().items() if v.is_floating_point()]
    with torch.no_grad():
        policy.state_dict()[names[0]].view(-1)[0] = float("inf")  # a diverged step: inf before NaN
        policy.state_dict()[names[-1]].view(-1)[-1] = float("-inf")
    assert nonfinite_weights(policy) == [names[0], names[-1]]


def test_save_refuses_a_mismatched_config(tmp_path) -> None:
    cfg = _cfg()
    policy = build_policy(cfg.policy)
    other = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, fusion="concat"))
    with pytest.raises(ConfigError, match="differs"):
        save_checkpoint(tmp_path / "c.pt", policy, other)
    assert not list(tmp_path.iterdir())


def _bad_files(tmp_path):
    cfg = _cfg()
    good = tmp_path / "good.pt"
    save_checkpoint(good, build_policy(cfg.policy), cfg)
    data = good.read_bytes()
    files = {}
    files["truncated"] = tmp_path / "truncated.pt"
    files["truncated"].write_bytes(data[: len(data) // 2])
    files["text"] = tmp_path / "notes.pt"
    files["text"].write_text("hello, not a checkpoint\n")
    files["foreign_tensors"] = tmp_path / "foreign.pt"
    torch.save({"weight": torch.zeros(3)}, files["foreign_tensors"])
    files["zip"] = tmp_path / "archive.pt"
    with zipfile.ZipFile(files["zip"], "w") as z:
        z.writestr("a.txt", "x")
    newer = torch.load(good, weights_only=True)
    newer["format_version"] = CHECKPOINT_FORMAT_VERSION + 1
    files["newer"] = tmp_path / "newer.pt"
    torch.save(newer, files["newer"])
    broken = torch.load(good, weights_only=True)
    broken["state_dict"].pop("action_mean")
    files["wrong_weights"] = tmp_path / "wrong.pt"
    torch.save(broken, files["wrong_weights"])
    files["missing"] = tmp_path / "missing.pt"
    return files


def test_bad_files_raise_checkpoint_error_naming_the_file(tmp_path) -> None:
    expected = {
        "truncated": "not a readable",
        "text": "not a readable",
        "foreign_tensors": "not an nr3d checkpoint",
        "zip": "not a readable",
        "newer": "newer than this nr3d",
        "wrong_weights": "do not match",
        "missing": "does not exist",
    }
    for kind, path in _bad_files(tmp_path).items():
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(path)
        msg = str(e.value)
        assert str(path) in msg, (kind, msg)
        assert expected[kind] in msg, (kind, msg)


def _corrupt_fields(tmp_path):
    """Checkpoints whose envelope is fine but whose fields have the wrong types."""
    cfg = _cfg()
    good = tmp_path / "good.pt"
    save_checkpoint(good, build_policy(cfg.policy), cfg, step=3)
    cases = {
        "step_text": ("step", "abc"),
        "step_negative": ("step", -1),
        "step_bool": ("step", True),
        "extra_list": ("extra", [1]),
        "optimizer_list": ("optimizer_state", [1, 2]),
        "optimizer_foreign_dict": ("optimizer_state", {"lr": 0.1}),
        "config_list": ("config", [1]),
        "config_section_list": ("config", {"policy": [1]}),
        "state_dict_non_tensor": ("state_dict", {"action_mean": "zeros"}),
    }
    files = {}
    for kind, (key, value) in cases.items():
        payload = torch.load(good, weights_only=True)
        payload[key] = value
        files[kind] = tmp_path / f"{kind}.pt"
        torch.save(payload, files[kind])
    return files


def test_corrupt_fields_raise_checkpoint_error_naming_the_file(tmp_path, capsys) -> None:
    expected = {
        "step_text": "step 'abc'; expected an integer >= 0",
        "step_negative": "step -1",
        "step_bool": "step True",
        "extra_list": "extra of type list; expected a dict",
        "optimizer_list": "invalid optimizer_state (a list)",
        "optimizer_foreign_dict": "invalid optimizer_state (a dict with keys ['lr'])",
        "config_list": "no config dict (found a list",
        "config_section_list": "invalid config",
        "state_dict_non_tensor": "are not named tensors",
    }
    files = _corrupt_fields(tmp_path)
    for kind, path in files.items():
        with pytest.raises(CheckpointError) as e:
            load_checkpoint(path)
        msg = str(e.value)
        assert str(path) in msg and expected[kind] in msg, (kind, msg)
    # the exporter exits 2 with the message (no traceback)
    from nr3d_export.onnx_export import main as export_main

    assert export_main([str(files["step_text"]), "--no-verify"]) == 2
    err = capsys.readouterr().err
    assert str(files["step_text"]) in err and "expected an integer" in err
    assert not list(tmp_path.glob("*.onnx"))
