"""``nr3d-sim record``: expert demonstrations through the CAN path into a LeRobot v3 dataset."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from nr3d_clients.sim.arm_model import JOINT_NAMES
from nr3d_clients.sim.cli import main
from nr3d_clients.sim.env import KochSim
from nr3d_clients.sim.recorder import CanDrive, run_expert_episode
from nr3d_clients.sim.tasks import get_task
from nr3d_export.data.lerobot import LeRobotDataset


@pytest.mark.parametrize("task", ["stack_cube", "place_in_bin"])
def test_expert_succeeds_through_bridge_and_can_motors(task):
    sim = KochSim(task, image_size=(32, 40))
    drive = CanDrive(sim)
    try:
        sim.reset(task, 4)
        assert run_expert_episode(sim, drive)
        # Every command went over the bus to the simulated firmware, none was clipped by the bridge's limits.
        assert drive.bank.frame_counts("gripper")["command"] > get_task(task).max_ticks() // 3
        assert drive.bridge.rejected_targets == 0
    finally:
        drive.close()
        sim.close()


def test_record_writes_a_dataset_the_lerobot_reader_reads(tmp_path, capsys):
    out = tmp_path / "touch"
    rc = main(
        ["record", "--task", "touch_cube", "--episodes", "2", "--out", str(out), "--seed", "3",
         "--image-size", "48x64", "--depth", "--quiet"]
    )  # fmt: skip
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["saved"] == 2 and summary["failed"] == 0

    ds = LeRobotDataset(out)
    assert ds.num_episodes == 2 and ds.num_frames == summary["frames"]
    assert ds.image_size == (48, 64)
    sim = KochSim("touch_cube", image_size=(48, 64))
    k = ds.intrinsics
    assert set(k) == {"front", "top"}
    np.testing.assert_allclose(k["top"], sim.intrinsics("top"), rtol=1e-6)
    ep = ds.episode(0)
    assert ep["images"]["front"].shape[1:] == (48, 64, 3)
    state, action = ep["state"], ep["action"]
    assert state.shape[1] == len(JOINT_NAMES) == action.shape[1]
    # state is what the motors measured, action the targets sent: the arm follows the targets with a lag.
    assert np.abs(state[-1] - action[-1]).max() < 0.1
    assert np.abs(np.diff(action, axis=0)).max() > 0
    assert ds.frame(0)["task"] == get_task("touch_cube").instruction
    depth = ds.depth("top")
    assert depth.shape == (ds.num_frames, 48, 64)
    assert 0.3 < float(np.median(depth)) < 0.7  # metres: the table is 0.6 m below the top camera
    sim.close()


def test_record_refuses_bad_input_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "bad"
    with pytest.raises(SystemExit):
        main(
            [
                "record",
                "--task",
                "touch_cube",
                "--episodes",
                "1",
                "--out",
                str(out),
                "--image-size",
                "96by128",
            ]
        )
    assert "96by128" in capsys.readouterr().err
    rc = main(
        ["record", "--task", "touch_cube", "--episodes", "1", "--out", str(out), "--cameras", "front,roof"]
    )
    assert rc == 2 and "roof" in capsys.readouterr().err
    rc = main(["record", "--task", "touch_cube", "--episodes", "0", "--out", str(out)])
    assert rc == 2 and "episodes" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.iterdir())


def test_record_refuses_seeds_outside_the_training_split_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "leak"
    # 5 episodes try up to 15 seeds: 999990..1000004 would include the eval split's first layouts.
    rc = main(["record", "--task", "touch_cube", "--episodes", "5", "--out", str(out), "--seed", "999990"])
    err = capsys.readouterr().err
    assert rc == 2 and "evaluation split" in err and "1000004" in err
    rc = main(["record", "--task", "touch_cube", "--episodes", "1", "--out", str(out), "--seed", "-3"])
    err = capsys.readouterr().err
    assert rc == 2 and "seed must be an integer >= 0, got -3" in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())


def test_record_into_a_path_below_a_file_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("not a directory")
    rc = main(
        ["record", "--task", "touch_cube", "--episodes", "1", "--out", str(tmp_path / "notes.txt" / "ds")]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "notes.txt' is a file, not a directory" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_ctrl_c_while_recording_exits_130_and_leaves_nothing(tmp_path):
    # A real SIGINT to a real recording process, once its dataset writer exists (the hidden partial directory).
    proc = subprocess.Popen(
        [sys.executable, "-m", "nr3d_clients.sim.cli", "record", "--task", "stack_cube", "--episodes", "3",
         "--out", str(tmp_path / "ds"), "--image-size", "32x40", "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # a background shell ignores SIGINT
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not any(p.name.startswith(".ds.partial-") for p in tmp_path.iterdir()):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    time.sleep(1.0)  # inside the first episode
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err and "nothing was written" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # no dataset, no partial directory
