"""nr3d-train end to end on tiny synthetic datasets: learning, checkpoints, plots, resume, determinism, bad input."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch
from nr3d_export.checkpoint import load_checkpoint
from nr3d_export.config import get_config
from nr3d_export.data.lerobot import LeRobotDataset
from nr3d_export.data.synthetic import write_synthetic_dataset
from nr3d_export.data.torch_dataset import BCDataset, DepthPairs
from nr3d_export.model.policy import build_policy
from nr3d_export.train import (
    _parse_set,
    best_path_for,
    evaluate,
    lr_factor,
    main,
    restore_rng,
    resume_seeds,
    split_episodes,
    train,
)

from nr3d_serve.errors import ConfigError

# one thread: on a shared two-core box a second OpenMP thread mostly spins waiting for the first
torch.set_num_threads(1)

# A model small enough to learn in seconds on two shared cores: every stage of the pipeline is still there.
SMALL = {
    "image_size": [32, 32],
    "cnn_channels": [8, 16, 32],
    "depth_channels": [4, 8],
    "hidden_dim": 32,
    "ff_dim": 64,
    "n_heads": 2,
    "enc_layers": 1,
    "vae_enc_layers": 1,
    "latent_dim": 8,
    "chunk_size": 5,
    "warmup_steps": 10,
    "log_every": 10,
}
SET_ARGS = [a for k, v in SMALL.items() for a in ("--set", f"{k}={json.dumps(v)}")]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(
        tmp_path_factory.mktemp("data") / "ds", episodes=3, frames=20, image_size=(32, 32)
    )


def test_batches_have_the_loss_format_and_pad_past_the_episode_end(dataset):
    ds = LeRobotDataset(dataset)
    cfg = get_config("tiny", image_size=(48, 40), chunk_size=5).policy
    data = BCDataset(ds, cfg, ds.intrinsics, episodes=[1])
    assert len(data) == 20
    b = data.batch(torch.tensor([0, 17, 19]))
    assert b["images"].shape == (3, 2, 48, 40, 3) and b["images"].dtype == torch.uint8
    assert b["state"].shape == (3, 6) and b["actions"].shape == (3, 5, 6)
    ep = ds.episodes[1]
    np.testing.assert_allclose(b["actions"][0].numpy(), ds.action[ep.from_index : ep.from_index + 5])
    # frame 17 of 20: actions 17, 18, 19, then the last action repeated and flagged as padding
    assert b["action_is_pad"][1].tolist() == [False, False, False, True, True]
    last = ds.action[ep.to_index - 1]
    np.testing.assert_allclose(b["actions"][1, 3:].numpy(), np.stack([last, last]))
    assert b["action_is_pad"][2].tolist() == [False, True, True, True, True]
    # intrinsics follow the resize 32x32 -> 48x40: fx, cx scale with width, fy, cy with height
    k0 = ds.intrinsics["front"]
    k = b["intrinsics"][0, 0].numpy()
    np.testing.assert_allclose(
        k[[0, 0, 1, 1], [0, 2, 1, 2]],
        k0[[0, 0, 1, 1], [0, 2, 1, 2]] * [40 / 32, 40 / 32, 1.5, 1.5],
        rtol=1e-6,
    )

    aug = BCDataset(ds, cfg, ds.intrinsics, episodes=[1], augment=True, crop_scale=0.75, seed=1)
    a = aug.batch(torch.tensor([0]))
    assert a["images"].shape == (1, 2, 48, 40, 3)
    # a crop of 0.75 of each side zooms in: focal lengths grow by 1/0.75 on top of the resize
    np.testing.assert_allclose(a["intrinsics"][0, 0, 0, 0].item(), k[0, 0] / 0.75, rtol=0.03)


# Built in a fresh process so its resident memory is the datasets' alone: the images of three 40-frame episodes,
# stored at 24x32, are decoded at 192x256 for two cameras (35 MiB), far above the interpreter's own noise.
_MEMORY_PROBE = """
import json, sys
import torch
from nr3d_export.config import get_config
from nr3d_export.data.lerobot import LeRobotDataset
from nr3d_export.data.torch_dataset import BCDataset
from nr3d_export.train import split_episodes

def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096

ds = LeRobotDataset(sys.argv[1])
cfg = get_config("tiny", image_size=(192, 256), chunk_size=5).policy
train_eps, val_eps = split_episodes(ds.num_episodes, 0.34, 0)
ds.frame(0)  # decodes the small stored-size frames (0.5 MiB): OpenCV's and FFmpeg's own memory is in place
before = rss()
train = BCDataset(ds, cfg, ds.intrinsics, train_eps, augment=True)
val = BCDataset(ds, cfg, ds.intrinsics, val_eps)
grown = rss() - before
print(json.dumps({"grown": grown, "decoded": sum(im.nbytes for im in train.images), "val": val_eps}))
"""


def test_training_and_validation_datasets_share_one_decoded_copy_of_the_frames(tmp_path):
    """nr3d-train builds a training and a validation BCDataset on one reader: the frames are decoded once, into
    one uint8 array per camera that the reader caches and both datasets index (each its own episodes' rows), not
    three copies of all N frames."""
    root = write_synthetic_dataset(tmp_path / "ds", episodes=3, frames=40, image_size=(24, 32))
    size = (192, 256)
    ds = LeRobotDataset(root)
    cfg = get_config("tiny", image_size=size, chunk_size=5).policy
    train_eps, val_eps = split_episodes(ds.num_episodes, 0.34, 0)
    assert train_eps and val_eps
    train = BCDataset(ds, cfg, ds.intrinsics, train_eps, augment=True, seed=2)
    val = BCDataset(ds, cfg, ds.intrinsics, val_eps)
    decoded = {c: ds.images(c, size) for c in cfg.cameras}  # the reader's cache: the same arrays again
    assert len(train.images) == len(val.images) == len(cfg.cameras) == 2
    buffers = set()
    for c, tr, va in zip(cfg.cameras, train.images, val.images, strict=True):
        assert tuple(tr.shape) == (ds.num_frames, *size, 3) and tr.dtype == torch.uint8
        assert np.shares_memory(tr.numpy(), va.numpy()) and np.shares_memory(tr.numpy(), decoded[c])
        assert tr.data_ptr() == va.data_ptr() == decoded[c].ctypes.data
        buffers |= {(t.untyped_storage().data_ptr(), t.untyped_storage().nbytes()) for t in (tr, va)}
    # all the decoded image storage the reader and both datasets hold: one array per camera, 1x the decoded size
    one_copy = sum(a.nbytes for a in decoded.values())
    assert one_copy == 2 * ds.num_frames * 192 * 256 * 3
    assert sum(n for _, n in buffers) == one_copy

    # each dataset's samples are exactly the reader's rows of its own episodes
    kept = {c: a.copy() for c, a in decoded.items()}
    for data, eps in ((train, train_eps), (val, val_eps)):
        rows = np.concatenate([np.arange(ds.episodes[e].from_index, ds.episodes[e].to_index) for e in eps])
        np.testing.assert_array_equal(data.frames.numpy(), rows)
        b = data.batch(torch.arange(len(data)))  # the training set's are random crops of these frames
        assert b["images"].shape == (len(rows), 2, *size, 3)
        data.augment = False
        b = data.batch(torch.arange(len(data)))
        for n, c in enumerate(cfg.cameras):
            np.testing.assert_array_equal(b["images"][:, n].numpy(), decoded[c][rows])
        np.testing.assert_array_equal(b["state"].numpy(), ds.state[rows])
        np.testing.assert_array_equal(b["actions"][:, 0].numpy(), ds.action[rows])
    for c in cfg.cameras:  # batches and crops are new tensors: nothing wrote into the shared frames
        np.testing.assert_array_equal(decoded[c], kept[c])

    # and in memory: building both datasets grows the resident set by about one decoded copy, not two or three
    probe = subprocess.run(
        [sys.executable, "-c", _MEMORY_PROBE, str(root)],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert probe.returncode == 0, probe.stderr
    got = json.loads(probe.stdout.strip().splitlines()[-1])
    assert got["decoded"] == one_copy and got["val"] == val_eps
    assert 0.8 * one_copy < got["grown"] < 1.4 * one_copy, (got["grown"] / one_copy, got)


def test_depth_pairs_index_the_shared_frames(tmp_path):
    """Depth pretraining's RGB-D pairs view the reader's decoded frames too, and draw the same pairs as when
    they held their own copy: pair k is frame rows[k % R] of camera k // R."""
    root = write_synthetic_dataset(tmp_path / "ds", episodes=3, frames=10, image_size=(32, 32), depth=True)
    ds = LeRobotDataset(root)
    cfg = get_config("tiny", image_size=(24, 40)).policy
    pairs = DepthPairs(ds, cfg, [0, 2], batch_size=6, batches_per_pass=3, seed=5)
    rows = np.r_[0:10, 20:30]
    assert len(pairs) == 2 * len(rows)
    for c, im in zip(("front", "side"), pairs.images, strict=True):
        assert np.shares_memory(im.numpy(), ds.images(c, (24, 40)))
    gen = torch.Generator().manual_seed(5)
    copied = np.concatenate([ds.images(c, (24, 40))[rows] for c in ("front", "side")])  # the old layout
    for b in pairs:
        ks = torch.randint(len(copied), (6,), generator=gen).numpy()
        np.testing.assert_array_equal(b["images"].numpy(), copied[ks])
        np.testing.assert_array_equal(b["depth"].numpy(), pairs.depth.numpy()[ks])


def test_overfits_writes_checkpoint_and_plot_then_resumes(dataset, tmp_path, capsys):
    out = tmp_path / "run" / "tiny.pt"
    args = [
        str(dataset),
        "--config",
        "tiny",
        "--out",
        str(out),
        "--batch-size",
        "8",
        "--lr",
        "1e-3",
        "--quiet",
    ]
    assert main([*args, "--steps", "100", "--val-every", "50", *SET_ARGS]) == 0
    ck = load_checkpoint(out)
    assert ck.step == 100
    assert ck.config.policy.cameras == ("front", "side") and ck.config.policy.image_size == (32, 32)
    curve = [v for _, v in ck.extra["history"]["train"]]
    assert len(curve) == 100
    start, end = np.mean(curve[:5]), np.mean(curve[-10:])
    assert end < 0.3 * start, (start, end)
    assert [s for s, _ in ck.extra["history"]["val"]] == [50, 100]
    png = out.with_name("tiny.loss.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # the trained policy, in robot units, predicts its training frames far better than their mean action
    ds = LeRobotDataset(dataset)
    train_eps = ck.extra["recipe"]["train_episodes"]
    rows = np.concatenate([np.arange(ds.episodes[e].from_index, ds.episodes[e].to_index) for e in train_eps])
    data = BCDataset(ds, ck.config.policy, ds.intrinsics, train_eps)
    b = data.batch(torch.arange(len(data)))
    with torch.no_grad():
        pred = ck.policy(b["images"], b["intrinsics"], b["state"])[:, 0].numpy()  # (N, A)
    target = ds.action[rows]
    err = np.mean((pred - target) ** 2)
    baseline = np.mean((target - target.mean(0)) ** 2)
    assert err < 0.3 * baseline, (err, baseline)

    assert main([str(dataset), "--out", str(out), "--resume", "--steps", "105", "--quiet"]) == 0
    ck2 = load_checkpoint(out)
    assert ck2.step == 105 and len(ck2.extra["history"]["train"]) == 105
    assert ck2.config.policy == ck.config.policy and ck2.config.train.lr == 1e-3  # the run's settings kept
    assert "resuming from" in capsys.readouterr().err


def test_a_config_may_train_on_a_subset_of_the_dataset_cameras(dataset, tmp_path):
    """A one-camera policy from a two-camera recording: the config names the camera it wants."""
    cfg_file = tmp_path / "front.json"
    cfg_file.write_text(json.dumps({"base": "tiny", "policy": {"cameras": ["front"]}}))
    out = tmp_path / "front.pt"
    args = [str(dataset), "--config", str(cfg_file), "--out", str(out), "--steps", "2", "--quiet", *SET_ARGS]
    assert main(args) == 0
    ck = load_checkpoint(out)
    assert ck.config.policy.cameras == ("front",)
    b = BCDataset(LeRobotDataset(dataset), ck.config.policy, LeRobotDataset(dataset).intrinsics).batch(
        torch.arange(2)
    )
    assert b["images"].shape[1] == 1  # one camera's frames, not both
    with torch.no_grad():
        assert ck.policy(b["images"], b["intrinsics"], b["state"]).shape[0] == 2
    # the same on the command line, as docs/training.md writes it: one name is a tuple of one
    out2 = tmp_path / "front2.pt"
    args = [str(dataset), "--out", str(out2), "--steps", "2", "--quiet", *SET_ARGS, "--set", "cameras=front"]
    assert main(args) == 0
    assert load_checkpoint(out2).config.policy.cameras == ("front",)


def _small_cfg(**kw):
    over = {k: tuple(v) if isinstance(v, list) else v for k, v in SMALL.items()}
    return get_config("tiny", **{**over, **kw})


def test_same_seed_same_curve_and_resume_continues_the_same_run(dataset, tmp_path):
    cfg = _small_cfg(steps=8, batch_size=4, val_every=100)
    a = train(dataset, cfg, tmp_path / "a.pt", progress=False)
    b = train(dataset, cfg, tmp_path / "b.pt", progress=False)
    assert a.train_curve == b.train_curve
    c = train(
        dataset, _small_cfg(steps=8, batch_size=4, val_every=100, seed=1), tmp_path / "c.pt", progress=False
    )
    assert c.train_curve != a.train_curve
    # 4 steps, then resume for the other 4: the same 8 losses as the uninterrupted run
    train(dataset, cfg, tmp_path / "d.pt", stop_after=4, progress=False)
    d = train(dataset, None, tmp_path / "d.pt", resume=True, progress=False)
    assert d.step == 8
    np.testing.assert_allclose([v for _, v in d.train_curve], [v for _, v in a.train_curve], rtol=1e-5)


def test_keep_best_keeps_the_weights_of_the_lowest_validation_loss_across_a_resume(dataset, tmp_path):
    """With keep_best, run.best.pt holds the weights that reached the lowest validation loss (re-evaluated, they
    give it again), at that step, whatever later validations say, and a resumed run keeps improving on it."""
    out = tmp_path / "run.pt"
    cfg = _small_cfg(steps=16, batch_size=4, val_every=2, lr=3e-3)
    train(dataset, cfg, out, stop_after=8, keep_best=True, progress=False)
    first = load_checkpoint(best_path_for(out))
    wild = tmp_path / "wild.pt"  # the same first part, resumed at a learning rate that makes it worse
    shutil.copy(out, wild)
    shutil.copy(best_path_for(out), best_path_for(wild))
    worse = train(dataset, None, wild, resume=True, keep_best=True, overrides={"lr": 0.1}, progress=False)
    assert min(v for s, v in worse.val_curve if s > 8) > first.extra["best"]["validation"]
    assert best_path_for(wild).read_bytes() == best_path_for(out).read_bytes()  # the first part's best stands
    res = train(dataset, None, out, resume=True, keep_best=True, progress=False)
    vals = res.val_curve
    assert [s for s, _ in vals] == list(range(2, 17, 2))
    step, low = min(vals, key=lambda x: x[1])
    best = load_checkpoint(best_path_for(out))
    assert best.step == step and best.extra["best"] == {"step": step, "validation": low}
    assert first.step == min(vals[:4], key=lambda x: x[1])[0]  # the best of the first part, then improved on
    ds = LeRobotDataset(dataset)
    val_eps = best.extra["recipe"]["val_episodes"]
    assert val_eps == load_checkpoint(out).extra["recipe"]["val_episodes"] and val_eps
    data = BCDataset(ds, best.config.policy, ds.intrinsics, val_eps)
    again = evaluate(best.policy, data, 4, torch.device("cpu"))
    assert again == pytest.approx(low, rel=1e-5)
    if step != 16:  # the last weights are another point of the curve: the best file is not a copy of them
        assert evaluate(load_checkpoint(out).policy, data, 4, torch.device("cpu")) != pytest.approx(low)
    # the best file is a checkpoint the exporter takes as it is
    from nr3d_export.onnx_export import main as export_main

    assert export_main([str(best_path_for(out)), "-o", str(tmp_path / "best.onnx"), "--no-verify"]) == 0
    # on the command line
    cli = tmp_path / "cli.pt"
    args = [str(dataset), "--out", str(cli), "--steps", "4", "--val-every", "2", "--keep-best", "--quiet"]
    assert main([*args, *SET_ARGS]) == 0
    assert load_checkpoint(best_path_for(cli)).step in (2, 4)
    # no validation episodes: nothing to pick the best by, refused before any training
    with pytest.raises(ConfigError, match="--keep-best needs validation episodes"):
        train(
            dataset, _small_cfg(steps=2, val_fraction=0.0), tmp_path / "n.pt", keep_best=True, progress=False
        )
    assert not (tmp_path / "n.pt").exists()


def test_resume_applies_a_new_lr_weight_decay_and_lr_backbone(dataset, tmp_path):
    """The optimizer state of the checkpoint must not bring back the old run's lr / base_lr / weight_decay."""
    out = tmp_path / "lr.pt"
    train(
        dataset, _small_cfg(steps=6, batch_size=2, val_every=100, lr=1e-3), out, stop_after=3, progress=False
    )
    argv = [str(dataset), "--out", str(out), "--resume", "--steps", "6", "--lr", "2e-4", "--quiet"]
    assert main([*argv, "--set", "weight_decay=0.03", "--set", "lr_backbone=5e-5"]) == 0
    ck = load_checkpoint(out)
    tcfg = ck.config.train
    assert (tcfg.lr, tcfg.weight_decay, tcfg.lr_backbone) == (2e-4, 0.03, 5e-5)
    saved = ck.optimizer_state["param_groups"]
    want = ck.policy.parameter_groups(tcfg)  # the same group order as the trainer's optimizer
    assert len(saved) == len(want)
    for g, w in zip(saved, want, strict=True):
        assert g["base_lr"] == w["lr"] and g["weight_decay"] == w["weight_decay"]
        # the last step (index 5) ran at the new peak times the schedule's factor
        assert g["lr"] == pytest.approx(w["lr"] * lr_factor(5, tcfg.warmup_steps, tcfg.steps))
    assert {g["base_lr"] for g in saved} == {2e-4, 5e-5}  # heads and fusion at --lr, the 2D backbone lower
    assert {g["weight_decay"] for g in saved} == {0.0, 0.03}


def test_resume_keeps_the_split_and_augmentation_of_the_checkpoint(dataset, tmp_path, capsys):
    out = tmp_path / "split.pt"
    cfg = _small_cfg(steps=6, batch_size=2, val_every=100, val_fraction=0.34)
    train(dataset, cfg, out, augment=True, stop_after=3, progress=False)
    first = load_checkpoint(out).extra["recipe"]
    assert len(first["val_episodes"]) == 1 and first["augment"] is True
    # a new seed and val_fraction would hold out two of the three episodes, one of them trained on so far
    argv = [str(dataset), "--out", str(out), "--resume", "--steps", "6", "--seed", "5", "--quiet"]
    assert main([*argv, "--set", "val_fraction=0.67"]) == 0
    err = capsys.readouterr().err
    ck = load_checkpoint(out)
    rec = ck.extra["recipe"]
    assert (rec["train_episodes"], rec["val_episodes"]) == (first["train_episodes"], first["val_episodes"])
    assert "keeping the checkpoint's split" in err
    assert rec["augment"] is True  # not switched off by resuming without --augment
    assert ck.step == 6 and ck.config.train.val_fraction == 0.67

    # the same dataset grown by an episode: refused, since the held-out episodes would not be the same
    grown = write_synthetic_dataset(tmp_path / "grown", episodes=4, frames=20, image_size=(32, 32))
    before = out.read_bytes()
    assert main([str(grown), "--out", str(out), "--resume", "--steps", "8", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "3 episodes" in err and "this dataset has 4" in err and str(out) in err
    assert out.read_bytes() == before
    # depth pretraining runs before a new run's first step: asked for on a resume it is refused, not skipped
    for ask in (["--depth-pretrain-steps", "50"], ["--set", "depth_pretrain_steps=50"]):
        assert main([*argv, *ask]) == 2
        err = capsys.readouterr().err
        assert "--depth-pretrain-steps 50 cannot be combined with --resume" in err
        assert out.read_bytes() == before


def test_resume_from_a_checkpoint_with_malformed_training_state_exits_2(dataset, tmp_path, capsys):
    out = tmp_path / "ok.pt"
    train(dataset, _small_cfg(steps=4, batch_size=2, val_every=100), out, stop_after=2, progress=False)
    good = torch.load(out, weights_only=True)
    cases = {
        "rng": ({**good["extra"], "rng": {"sampler": "not a state"}}, "invalid RNG state"),
        "history": ({**good["extra"], "history": {"train": [[1, "x"]]}}, "extra['history'] is malformed"),
        "split": (
            {**good["extra"], "recipe": {**good["extra"]["recipe"], "train_episodes": "all"}},
            "malformed split",
        ),
    }
    for kind, (extra, expected) in cases.items():
        bad = tmp_path / f"{kind}.pt"
        torch.save({**good, "extra": extra}, bad)
        argv = [str(dataset), "--out", str(tmp_path / "new.pt"), "--resume", str(bad), "--quiet"]
        assert main(argv) == 2, kind
        err = capsys.readouterr().err
        assert str(bad) in err and expected in err, (kind, err)
    assert not (tmp_path / "new.pt").exists()


def test_resume_gives_each_rank_its_own_random_streams():
    """A checkpoint holds rank 0's RNG states: rank 0 gets them back, other ranks derive their own."""
    with torch.random.fork_rng():
        sampler, augment = torch.Generator().manual_seed(11), torch.Generator().manual_seed(12)
        torch.manual_seed(13)
        saved = {
            "torch": torch.get_rng_state(),
            "sampler": sampler.get_state(),
            "augment": augment.get_state(),
        }

        def streams(rank: int, step: int = 40, seed: int = 3) -> tuple[bytes, bytes, bytes]:
            s, a = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
            restore_rng(
                saved, rank=rank, seed=seed, step=step, sampler=s, augment=a, device=torch.device("cpu")
            )
            return tuple(bytes(t.numpy()) for t in (s.get_state(), a.get_state(), torch.get_rng_state()))

        rank0 = streams(0)
        assert rank0 == tuple(bytes(saved[k].numpy()) for k in ("sampler", "augment", "torch"))
        rank1, rank2 = streams(1), streams(2)
        for other in (rank1, rank2):
            assert all(x != y for x, y in zip(other, rank0, strict=True))  # none of rank 0's streams
        assert all(x != y for x, y in zip(rank1, rank2, strict=True))
        assert len(set(rank1)) == 3  # sampler, augmentation and torch streams differ from each other
        assert streams(1) == rank1  # the same resume gives the same streams
        assert streams(1, step=41) != rank1 and streams(1, seed=4) != rank1
    assert resume_seeds(3, 1, 40) == resume_seeds(3, 1, 40) != resume_seeds(3, 2, 40)


def test_depth_pretraining_is_refused_for_the_2d_only_baseline(tmp_path, capsys):
    from nr3d_export.depth_pretrain import pretrain_depth

    policy = build_policy(_small_cfg(fusion="none").policy)
    batches = [{"images": torch.zeros(2, 32, 32, 3, dtype=torch.uint8), "depth": torch.ones(2, 32, 32)}]
    with pytest.raises(ConfigError, match=r"fusion = 'none'.*builds no depth net"):
        pretrain_depth(policy, batches, steps=1)
    # the trainer says so up front, before decoding the dataset or pretraining anything
    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, frames=10, image_size=(32, 32), depth=True)
    out = tmp_path / "none.pt"
    argv = [str(root), "--out", str(out), "--steps", "2", "--depth-pretrain-steps", "5", "--quiet", *SET_ARGS]
    assert main([*argv, "--set", "fusion=none"]) == 2
    err = capsys.readouterr().err
    assert (
        "--depth-pretrain-steps 5" in err and "fusion = 'none'" in err and "pretraining the depth" not in err
    )
    assert not out.exists()


def test_datasets_without_intrinsics_need_fov_or_implicit_mode(tmp_path, capsys):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, frames=10, image_size=(32, 32), fov_deg=None)
    base = [
        str(root),
        "--out",
        str(tmp_path / "x.pt"),
        "--steps",
        "2",
        "--batch-size",
        "2",
        "--quiet",
        *SET_ARGS,
    ]
    assert main(base) == 2
    err = capsys.readouterr().err
    assert "no camera intrinsics" in err and "--fov DEG" in err and "--intrinsics implicit" in err
    assert not (tmp_path / "x.pt").exists()

    assert main([*base, "--intrinsics", "implicit"]) == 0
    assert "implicit mode" in capsys.readouterr().err
    ck = load_checkpoint(tmp_path / "x.pt")
    assert ck.config.policy.intrinsics == "implicit" and not ck.policy.spec().intrinsics_required

    assert main([*base, "--fov", "55"]) == 0
    ck = load_checkpoint(tmp_path / "x.pt")
    assert ck.config.policy.fov_deg == 55.0 and ck.extra["recipe"]["intrinsics_source"] == "fov"


def test_bad_input_exits_2_with_a_message(dataset, tmp_path, capsys):
    out = str(tmp_path / "x.pt")

    def run(*argv):
        code = main([*argv, "--quiet"])
        return code, capsys.readouterr().err

    code, err = run(str(tmp_path / "missing"), "--out", out)
    assert code == 2 and "missing' does not exist" in err
    code, err = run(str(dataset), "--config", "tinyy", "--out", out)
    assert code == 2 and "unknown config 'tinyy'" in err and "'tiny'" in err
    code, err = run(str(dataset), "--out", out, "--steps", "0")
    assert code == 2 and "train.steps = 0 is invalid" in err
    code, err = run(str(dataset), "--out", out, "--set", "fusion=sum")
    assert code == 2 and "policy.fusion = 'sum' is invalid" in err
    code, err = run(str(dataset), "--out", out, "--set", "colour=1")
    assert code == 2 and "unknown setting 'colour'" in err
    cfg_file = tmp_path / "cams.json"
    cfg_file.write_text(json.dumps({"base": "tiny", "policy": {"cameras": ["left", "wrist"]}}))
    code, err = run(str(dataset), "--config", str(cfg_file), "--out", out)
    assert code == 2 and "['left', 'wrist']" in err and "['front', 'side']" in err
    code, err = run(str(dataset), "--out", out, "--resume")
    assert code == 2 and "x.pt' does not exist" in err
    code, err = run(str(dataset), "--out", out, "--depth-pretrain-steps", "3", *SET_ARGS)
    assert code == 2 and "has no depth" in err
    with pytest.raises(SystemExit) as e:  # argparse: a non-number
        main([str(dataset), "--out", out, "--steps", "many"])
    assert e.value.code == 2
    assert not (tmp_path / "x.pt").exists()
    # an --out that could never be saved is refused before the dataset is decoded, not after training
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("")
    for bad, msg in (
        (tmp_path / "adir", "is a directory"),
        (tmp_path / "afile" / "x.pt", "is not a directory"),
    ):
        code, err = run(str(dataset), "--out", str(bad))
        assert code == 2 and msg in err and "decoding" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("a")) == ["adir", "afile"]
    assert list((tmp_path / "adir").iterdir()) == []


def test_depth_pretraining_runs_before_policy_training(tmp_path, capsys):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, frames=10, image_size=(32, 32), depth=True)
    out = tmp_path / "d.pt"
    argv = [str(root), "--out", str(out), "--steps", "2", "--batch-size", "4", "--depth-pretrain-steps", "20"]
    assert main([*argv, "--quiet", *SET_ARGS]) == 0
    first, last = load_checkpoint(out).extra["recipe"]["depth_pretrain_loss"]
    assert last < first
    assert "pretraining the depth net for 20 steps" in capsys.readouterr().err


def test_a_frozen_depth_net_keeps_its_pretrained_weights_while_the_rest_trains(tmp_path, capsys):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, frames=10, image_size=(32, 32), depth=True)
    argv = [str(root), "--batch-size", "4", "--depth-pretrain-steps", "10", "--quiet", *SET_ARGS]

    def weights(name: str, steps: int, *extra: str) -> dict[str, dict[str, torch.Tensor]]:
        out = tmp_path / f"{name}.pt"
        assert main([*argv, "--out", str(out), "--steps", str(steps), *extra]) == 0
        sd = load_checkpoint(out).policy.state_dict()
        return {
            "depth": {k: v for k, v in sd.items() if k.startswith("depth_net.")},
            "rest": {k: v for k, v in sd.items() if not k.startswith("depth_net.")},
        }

    frozen = ["--set", "freeze_depth_net=true"]
    short, long = weights("short", 2, *frozen), weights("long", 8, *frozen)
    trained = weights("trained", 8)
    assert short["depth"] and all(torch.equal(v, long["depth"][k]) for k, v in short["depth"].items())
    assert any(not torch.equal(v, short["rest"][k]) for k, v in long["rest"].items())  # the rest trained on
    assert any(not torch.equal(v, short["depth"][k]) for k, v in trained["depth"].items())  # unfrozen: moves
    # the 2D-only baseline has no depth net to freeze; a resume may not flip the setting (optimizer groups)
    out = tmp_path / "none.pt"
    assert (
        main(
            [
                *argv[:1],
                "--out",
                str(out),
                "--steps",
                "2",
                "--quiet",
                *SET_ARGS,
                *frozen,
                "--set",
                "fusion=none",
            ]
        )
        == 2
    )
    assert "freeze_depth_net" in capsys.readouterr().err and not out.exists()
    before = (tmp_path / "long.pt").read_bytes()
    assert (
        main(
            [
                str(root),
                "--out",
                str(tmp_path / "long.pt"),
                "--resume",
                "--steps",
                "10",
                "--quiet",
                "--set",
                "freeze_depth_net=false",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "freeze_depth_net was True" in err and "resume with the run's own setting" in err
    assert (tmp_path / "long.pt").read_bytes() == before


def test_divergence_stops_with_the_step_and_last_checkpoint(dataset, tmp_path, capsys):
    out = tmp_path / "good.pt"
    argv = [str(dataset), "--out", str(out), "--batch-size", "2", "--quiet"]
    assert main([*argv, "--steps", "2", *SET_ARGS]) == 0
    # weights gone bad (e.g. a diverged run's checkpoint): one NaN poisons every prediction
    payload = torch.load(out, weights_only=True)
    name = next(k for k, v in payload["state_dict"].items() if v.is_floating_point() and "action_out" in k)
    payload["state_dict"][name].fill_(float("nan"))
    torch.save(payload, tmp_path / "bad.pt")
    code = main([*argv, "--steps", "4", "--resume", str(tmp_path / "bad.pt")])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "loss became nan at step 2" in err and "no checkpoint was written yet" in err
    assert load_checkpoint(out).step == 2  # the good checkpoint was not overwritten


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_environment_runs_distributed_data_parallel(dataset, tmp_path):
    env = {
        **os.environ,
        "RANK": "0",
        "LOCAL_RANK": "0",
        "WORLD_SIZE": "1",
        "MASTER_ADDR": "127.0.0.1",
        "MASTER_PORT": str(_free_port()),
        "OMP_NUM_THREADS": "1",
    }
    out = tmp_path / "ddp.pt"
    argv = [
        str(dataset),
        "--out",
        str(out),
        "--steps",
        "3",
        "--batch-size",
        "2",
        "--device",
        "cpu",
        "--quiet",
    ]
    proc = subprocess.run(
        [sys.executable, "-m", "nr3d_export.train", *argv, *SET_ARGS],
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr
    assert "1 processes" in proc.stderr
    ck = load_checkpoint(out)
    assert ck.step == 3 and ck.extra["recipe"]["world_size"] == 1


def test_a_fov_policy_gives_clients_without_intrinsics_the_pinhole_it_trained_with(tmp_path):
    """Trained with --fov on 48x64 frames at a 32x32 input, the policy saw fx = 0.75 fy (the pinhole is built at
    the stored size, then x and y scale separately). A client that sends no intrinsics must get that matrix, not
    a square-pixel pinhole built at the input size; the answer equals the one for the client's own K."""
    from nr3d_export.onnx_export import ExportOptions, export_checkpoint

    from nr3d_serve.runtime import OnnxPolicy
    from nr3d_serve.spec import Observation, intrinsics_from_fov, scale_intrinsics

    root = write_synthetic_dataset(
        tmp_path / "ds", episodes=2, frames=10, image_size=(48, 64), fov_deg=None, cameras=("front",)
    )
    ckpt = tmp_path / "x.pt"
    argv = [str(root), "--out", str(ckpt), "--steps", "2", "--batch-size", "2", "--quiet", "--fov", "60"]
    assert main([*argv, *SET_ARGS]) == 0
    res = export_checkpoint(ckpt, options=ExportOptions(random_samples=1), log=lambda *a: None)
    k_trained = scale_intrinsics(intrinsics_from_fov(48, 64, 60.0), 32 / 64, 32 / 48)
    policy = OnnxPolicy(res.onnx_path, threads=1)
    try:
        default = np.asarray(policy.spec.extra["default_intrinsics"]["front"])
        np.testing.assert_allclose(default, k_trained, rtol=1e-6)
        assert default[0, 0] == pytest.approx(0.75 * default[1, 1])
        rng = np.random.default_rng(0)
        image = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)  # as the camera sends it
        state = np.zeros(policy.spec.state_dim, np.float32)
        bare_obs = Observation({"front": image}, state)
        sent = {"front": intrinsics_from_fov(48, 64, 60.0)}  # the client's own K, at the size it sends
        told_obs = Observation({"front": image}, state, sent)
        # the matrix the graph is fed (at the input size): the trained one either way
        np.testing.assert_allclose(policy.prepare(bare_obs)[1][0], k_trained, rtol=1e-6)
        np.testing.assert_allclose(policy.prepare(told_obs)[1][0], k_trained, rtol=1e-6)
        np.testing.assert_allclose(policy.infer(bare_obs).actions, policy.infer(told_obs).actions, atol=1e-6)
    finally:
        policy.close()


def test_a_policy_trained_on_the_datasets_own_intrinsics_gets_no_made_up_default(tmp_path):
    """--fov on a dataset that stores its cameras' K is only the implicit-mode prior: the explicit policy
    trained on the stored K. A client that sends no intrinsics must be refused, not given a square pinhole
    from that unused field of view (fx = fy where training saw fx != fy)."""
    from nr3d_export.onnx_export import ExportOptions, export_checkpoint

    from nr3d_serve.errors import InputError
    from nr3d_serve.runtime import OnnxPolicy
    from nr3d_serve.spec import Observation, intrinsics_from_fov

    root = write_synthetic_dataset(
        tmp_path / "ds", episodes=2, frames=10, image_size=(48, 64), cameras=("front",)
    )
    ckpt = tmp_path / "k.pt"
    argv = [str(root), "--out", str(ckpt), "--steps", "2", "--batch-size", "2", "--quiet", "--fov", "70"]
    assert main([*argv, *SET_ARGS]) == 0
    assert load_checkpoint(ckpt).extra["recipe"]["intrinsics_source"] == "dataset"
    res = export_checkpoint(ckpt, options=ExportOptions(random_samples=1), log=lambda *a: None)
    policy = OnnxPolicy(res.onnx_path, threads=1)
    try:
        assert policy.spec.extra["intrinsics_source"] == "dataset"
        image = np.zeros((48, 64, 3), np.uint8)
        state = np.zeros(policy.spec.state_dim, np.float32)
        with pytest.raises(InputError, match="intrinsics for camera 'front' are required"):
            policy.infer(Observation({"front": image}, state))
        sent = {"front": intrinsics_from_fov(48, 64, 60.0)}
        assert (
            policy.infer(Observation({"front": image}, state, sent)).actions.shape[1]
            == policy.spec.action_dim
        )
    finally:
        policy.close()


def test_training_leaves_denormal_floats_as_it_found_them(dataset, tmp_path):
    """train() flushes denormals for speed while it runs; the setting is process-wide, so it is turned off
    again after."""
    tiny = torch.tensor([1e-38]) / 10  # a float32 denormal unless flushed to zero
    assert tiny.item() != 0.0
    argv = [str(dataset), "--out", str(tmp_path / "d.pt"), "--steps", "1", "--batch-size", "2", "--quiet"]
    assert main([*argv, *SET_ARGS]) == 0
    assert (torch.tensor([1e-38]) / 10).item() != 0.0
    seen: list[float] = []  # what a denormal is while the run logs its progress
    train(
        dataset,
        _small_cfg(steps=1, batch_size=2),
        tmp_path / "e.pt",
        progress=False,
        log=lambda _msg: seen.append((torch.tensor([1e-38]) / 10).item()),
    )
    assert seen and all(v == 0.0 for v in seen), seen
    assert (torch.tensor([1e-38]) / 10).item() != 0.0


def test_resume_with_ema_turned_off_trains_on_the_raw_weights_not_the_ema(dataset, tmp_path):
    """An EMA run's checkpoint holds the EMA weights and the raw ones in extra['train_weights']; resuming with
    ema_decay=0 must go on from the raw weights (those the optimizer state belongs to), not the average."""
    out = tmp_path / "ema.pt"
    train(
        dataset,
        _small_cfg(steps=8, batch_size=2, val_every=100, ema_decay=0.5),
        out,
        stop_after=3,
        progress=False,
    )
    first = load_checkpoint(out)
    raw = first.extra["train_weights"]
    ema = first.policy.state_dict()
    names = [n for n, _ in first.policy.named_parameters()]
    assert any(not torch.equal(raw[n], ema[n]) for n in names)
    # one more step at a negligible lr: the saved weights are where the resumed run started
    train(
        dataset,
        None,
        out,
        resume=True,
        overrides={"ema_decay": 0.0, "lr": 1e-12},
        stop_after=4,
        progress=False,
    )
    after = load_checkpoint(out).policy.state_dict()
    for n in names:
        torch.testing.assert_close(after[n], raw[n], rtol=0, atol=1e-6)


def test_non_finite_weights_never_overwrite_the_last_good_checkpoint(dataset, tmp_path, monkeypatch):
    """A finite loss whose gradient is NaN turns every weight NaN in the update; the next checkpoint must not be
    written over the good one (and then be called 'last good')."""
    from nr3d_export.model.policy import Nr3dPolicy
    from nr3d_export.train import TrainingDiverged

    real, calls = Nr3dPolicy.loss, []

    def loss(self, batch):
        value, terms = real(self, batch)
        calls.append(1)
        if len(calls) == 4:  # forward finite, backward NaN: sqrt'(0) = inf times the where's 0
            p = next(self.parameters())
            value = value + torch.where(torch.tensor(True), torch.zeros(()), torch.sqrt(p.sum() * 0))
        return value, terms

    monkeypatch.setattr(Nr3dPolicy, "loss", loss)
    out = tmp_path / "run.pt"
    with pytest.raises(TrainingDiverged, match=r"step 2\)"):
        train(dataset, _small_cfg(steps=6, batch_size=2, val_every=100, ckpt_every=2), out, progress=False)
    ck = load_checkpoint(out)
    assert ck.step == 2
    assert all(v.isfinite().all() for v in ck.policy.state_dict().values() if v.is_floating_point())


def test_set_with_a_number_for_a_list_field_exits_2(dataset, tmp_path, capsys):
    for item, field in (("cnn_channels=64", "cnn_channels"), ("down_dims=64", "down_dims")):
        code = main([str(dataset), "--out", str(tmp_path / "x.pt"), "--quiet", "--set", item])
        err = capsys.readouterr().err
        assert code == 2 and f"policy.{field} = 64 is invalid" in err, err
    code = main(
        [
            str(dataset),
            "--out",
            str(tmp_path / "x.pt"),
            "--quiet",
            "--set",
            "backbone=vit",
            "--set",
            "vit_heads=0",
        ]
    )
    assert code == 2 and "policy.vit_heads = 0 is invalid" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("config", "needle"),
    [
        ({"policy": None}, "config section 'policy' is None; expected an object of policy settings"),
        ({"policy": [1]}, "config section 'policy' is [1]; expected an object"),
        ({"train": "fast"}, "config section 'train' is 'fast'; expected an object"),
        ({"base": ["tiny"]}, "config 'base' is ['tiny']; expected the name of a preset"),
        # these passed validation and failed with Path(5) only after the dataset was decoded
        ({"policy": {"backbone": "resnet18", "pretrained": 5}}, "policy.pretrained = 5 is invalid"),
        ({"policy": {"depth_model_path": 7}}, "policy.depth_model_path = 7 is invalid"),
        # an empty path trained silently without the pretrained weights
        ({"policy": {"backbone": "resnet18", "pretrained": ""}}, "policy.pretrained = '' is invalid"),
    ],
)
def test_a_config_file_with_wrong_types_exits_2_naming_the_field(dataset, tmp_path, capsys, config, needle):
    path = tmp_path / "c.json"
    path.write_text(json.dumps(config))
    code = main([str(dataset), "--config", str(path), "--out", str(tmp_path / "x.pt"), "--quiet", *SET_ARGS])
    err = capsys.readouterr().err
    assert code == 2 and needle in err, err
    assert not (tmp_path / "x.pt").exists()


def test_a_set_path_with_a_comma_stays_one_path_and_a_missing_one_is_said_before_decoding(
    dataset, tmp_path, capsys
):
    """``--set`` splits a,b into a list for list fields, never a path: /w/a,b.pt is one file, and as it does not
    exist the run stops before the dataset is decoded, naming it."""
    out = str(tmp_path / "x.pt")
    code = main(
        [str(dataset), "--out", out, "--quiet", "--set", "backbone=resnet18", "--set", "pretrained=/w/a,b.pt"]
    )
    err = capsys.readouterr().err
    assert code == 2 and "policy.pretrained '/w/a,b.pt' does not exist" in err and "decoding" not in err, err
    assert _parse_set(["cameras=front,top", "depth_model_path=/m/da,v2"]) == {
        "cameras": ["front", "top"],
        "depth_model_path": "/m/da,v2",
    }
