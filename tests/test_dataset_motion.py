"""Motion export/import: Unitree CSV round trip, mjlab's own loader on the npz."""

from __future__ import annotations

import json

import numpy as np
import pytest

from datagen.cli import main
from datagen.dataset.motion import resample
from datagen.dataset.reader import open_dataset
from datagen.dataset.validate import validate
from datagen.sim import g1
from datagen.sim.kinematics import body_poses, robot_body_names
from datagen.sim.rotations import quat_geodesic, quat_normalize, quat_slerp


def _episode(root, i, names):
    return open_dataset(root).episode_frames(i, names)


def test_resample_slerps_quaternions():
    t_in = np.array([0.0, 1.0])
    qa = np.array([1.0, 0.0, 0.0, 0.0])
    qb = np.array([np.cos(1.5), 0.0, 0.0, np.sin(1.5)])  # 3 rad about z
    pos, quat, jp = resample(t_in, np.array([0.0, 0.25, 0.5, 1.0]), pos=np.zeros((2, 3)),
                             quat=np.stack([qa, qb]), joints=np.array([[0.0], [2.0]]))
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat[1], quat_slerp(qa, qb, 0.25), atol=1e-12)
    # Constant angular rate: a quarter of the way is a quarter of the angle
    # (element-wise lerp would not be, for a 3-rad turn).
    assert quat_geodesic(qa, quat[1]) == pytest.approx(0.75, abs=1e-9)
    np.testing.assert_allclose(jp[:, 0], [0.0, 0.5, 1.0, 2.0])


def test_unitree_csv_round_trip(short_dataset, tmp_path, capsys):
    csv_dir = tmp_path / "csv"
    assert main(["dataset", "export", str(short_dataset), "--format", "unitree-csv",
                 "--out", str(csv_dir)]) == 0
    capsys.readouterr()
    files = sorted(csv_dir.glob("*.csv"))
    assert len(files) == 2
    rows = np.loadtxt(files[0], delimiter=",")
    assert rows.shape[1] == 3 + 4 + 29
    src = _episode(short_dataset, 0, ["observation.state", "observation.root_pose"])
    n = len(src["observation.state"])
    assert len(rows) == int(np.floor((n - 1) / 50 * 30 + 1e-6)) + 1  # 30 fps
    # Quaternion column order is x, y, z, w.
    np.testing.assert_allclose(rows[0, 3:7], src["observation.root_pose"][0, [4, 5, 6, 3]],
                               atol=1e-6)

    out = tmp_path / "imported"
    assert main(["dataset", "import", str(csv_dir), "--format", "unitree-csv",
                 "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["episodes"] == 2
    assert validate(out)["ok"]
    he = [json.loads(x) for x in (out / "meta" / "haul_episodes.jsonl").read_text()
          .splitlines()]
    assert [e["object"] for e in he] == ["none", "none"]
    back = _episode(out, 0, ["observation.state", "observation.root_pose",
                             "observation.object_pose", "observation.anchor_pose"])
    m = len(back["observation.state"])
    assert abs(m - n) <= 2
    q0, q1 = src["observation.state"][:m].astype(float), back["observation.state"].astype(float)
    err = np.abs(q0 - q1)
    assert err.max() < 0.05 and err.mean() < 0.003, (err.max(), err.mean())
    r0 = src["observation.root_pose"][:m].astype(float)
    r1 = back["observation.root_pose"].astype(float)
    assert np.abs(r0[:, :3] - r1[:, :3]).max() < 0.01
    assert quat_geodesic(quat_normalize(r0[:, 3:]), quat_normalize(r1[:, 3:])).max() < 0.02
    # Object convention: zeros + identity quaternion.
    np.testing.assert_array_equal(back["observation.object_pose"],
                                  np.tile([0, 0, 0, 1, 0, 0, 0], (m, 1)))
    # Body poses come from forward kinematics.
    p, _ = body_poses(r1, q1, bodies=["torso_link"])
    np.testing.assert_allclose(back["observation.anchor_pose"][:, :3], p[:, 0], atol=1e-5)


def test_mjlab_npz_loads_in_mjlab_with_haul_body_poses(short_dataset, tmp_path):
    import torch
    from mjlab.asset_zoo.robots.unitree_g1.g1_constants import get_g1_robot_cfg
    from mjlab.entity import Entity
    from mjlab.tasks.tracking.mdp.commands import MotionLoader

    out = tmp_path / "npz"
    assert main(["dataset", "export", str(short_dataset), "--format", "mjlab-npz",
                 "--out", str(out)]) == 0
    f = sorted(out.glob("*.npz"))[0]
    robot = Entity(get_g1_robot_cfg())
    assert list(robot.body_names) == robot_body_names()
    tracked = ("pelvis", "left_ankle_roll_link", "torso_link", "left_wrist_yaw_link",
               "right_elbow_link")
    idx = torch.tensor(robot.find_bodies(tracked, preserve_order=True)[0], dtype=torch.long)
    motion = MotionLoader(str(f), idx, device="cpu")
    src = _episode(short_dataset, 0, ["observation.state", "observation.root_pose",
                                      "observation.velocity", "observation.anchor_pose",
                                      "observation.root_velocity"])
    n = len(src["observation.state"])
    assert motion.time_step_total == n
    assert float(np.load(f)["fps"][0]) == 50.0
    np.testing.assert_allclose(motion.joint_pos.numpy(), src["observation.state"], atol=1e-6)
    np.testing.assert_allclose(motion.joint_vel.numpy(), src["observation.velocity"], atol=1e-5)
    pos, quat = body_poses(src["observation.root_pose"].astype(float),
                           src["observation.state"].astype(float), bodies=list(tracked))
    np.testing.assert_allclose(motion.body_pos_w.numpy(), pos, atol=1e-5)
    np.testing.assert_allclose(motion.body_quat_w.numpy(), quat, atol=1e-5)
    # The recorded torso pose agrees with the recomputed one to within a
    # physics substep of motion (the recorder reads xpos from before the
    # last mj_step's qpos update: ≈ 4 mm at walking speed).
    np.testing.assert_allclose(motion.body_pos_w.numpy()[:, 2],
                               src["observation.anchor_pose"][:, :3], atol=1e-2)
    # Velocities: the pelvis's is the recorded root velocity (world linear).
    np.testing.assert_allclose(motion.body_lin_vel_w.numpy()[:, 0],
                               src["observation.root_velocity"][:, :3], atol=1e-5)
    # And the body velocities match finite differences of the body positions.
    fd = np.gradient(pos[:, 3], 1 / 50, axis=0)
    assert np.median(np.abs(fd - motion.body_lin_vel_w.numpy()[:, 3])) < 0.02


def test_mjlab_npz_import(short_dataset, tmp_path, capsys):
    out = tmp_path / "npz"
    assert main(["dataset", "export", str(short_dataset), "--format", "mjlab-npz",
                 "--out", str(out)]) == 0
    ds = tmp_path / "from_npz"
    assert main(["dataset", "import", str(sorted(out.glob("*.npz"))[1]), "--format",
                 "mjlab-npz", "--out", str(ds)]) == 0
    capsys.readouterr()
    obj = ["observation.object_pose", "observation.object_velocity", "observation.hand_state"]
    src = _episode(short_dataset, 1, ["observation.state", *obj])
    back = _episode(ds, 0, ["observation.state", *obj])
    np.testing.assert_allclose(back["observation.state"], src["observation.state"],
                               atol=1e-5)  # same fps: no resampling
    # The object and the grip come back as they were recorded.
    for k in obj:
        np.testing.assert_allclose(back[k], src[k], atol=1e-6, err_msg=k)
    assert src["observation.hand_state"].min() == 1.0
    he = json.loads((ds / "meta" / "haul_episodes.jsonl").read_text().splitlines()[0])
    assert he["object"] == "scaffold_frame" and he["source_layout"] == "mjlab"
    assert main(["dataset", "import", str(out), "--format", "unitree-csv", "--out",
                 str(tmp_path / "bad")]) == 2
    assert "no .csv files" in capsys.readouterr().err


def _holosoma_npz(path, short_dataset, npz, *, perm):
    """A holosoma-layout motion built from haul's episode 0 and its mjlab export ``npz``:
    qpos-style joint_pos (T, 36), body 0 world, the object as the scene's last body,
    joints stored in the order ``perm``, float64."""
    src = _episode(short_dataset, 0, ["observation.root_pose", "observation.state",
                                      "observation.root_velocity", "observation.velocity",
                                      "observation.object_pose",
                                      "observation.object_velocity"])
    src = {k: v.astype(np.float64) for k, v in src.items()}
    z = np.load(npz)
    n = len(src["observation.state"])
    op, ov = src["observation.object_pose"], src["observation.object_velocity"]
    world = {"body_pos_w": np.zeros((n, 1, 3)), "body_quat_w": np.tile([1.0, 0, 0, 0], (n, 1, 1)),
             "body_lin_vel_w": np.zeros((n, 1, 3)), "body_ang_vel_w": np.zeros((n, 1, 3))}
    obj = {"body_pos_w": op[:, None, :3], "body_quat_w": op[:, None, 3:],
           "body_lin_vel_w": ov[:, None, :3], "body_ang_vel_w": ov[:, None, 3:]}
    bodies = {k: np.concatenate([world[k], z[k].astype(np.float64), obj[k]], axis=1)
              for k in world}
    names = np.array(g1.JOINT_NAMES)[perm]
    np.savez(path, fps=np.array([50.0]),
             joint_pos=np.concatenate([src["observation.root_pose"],
                                       src["observation.state"][:, perm]], axis=1),
             joint_vel=np.concatenate([src["observation.root_velocity"],
                                       src["observation.velocity"][:, perm]], axis=1),
             joint_names=names, body_names=np.array(["world", *z["body_names"], "frame_body"]),
             object_pos_w=op[:, :3], object_quat_w=op[:, 3:], object_lin_vel_w=ov[:, :3],
             object_ang_vel_w=ov[:, 3:], **bodies)
    return src


def test_holosoma_npz_imports_by_name_and_round_trips_the_object(short_dataset, tmp_path,
                                                                 capsys):
    from datagen.dataset.writer import environment_state

    npz = tmp_path / "npz"
    assert main(["dataset", "export", str(short_dataset), "--format", "mjlab-npz",
                 "--out", str(npz)]) == 0
    first = sorted(npz.glob("*.npz"))[0]
    z = np.load(first)
    assert list(z["joint_names"]) == list(g1.JOINT_NAMES)
    assert z["body_pos_w"].shape[1] == len(z["body_names"])
    perm = np.random.default_rng(0).permutation(g1.NUM_JOINTS)
    holo = tmp_path / "holosoma" / "motion.npz"
    holo.parent.mkdir()
    src = _holosoma_npz(holo, short_dataset, first, perm=perm)
    h = np.load(holo)
    assert h["joint_pos"].shape == (len(src["observation.state"]), 36)
    assert h["joint_vel"].shape[1] == 35 and h["joint_pos"].dtype == np.float64

    ds = tmp_path / "from_holosoma"
    assert main(["dataset", "import", str(holo), "--format", "mjlab-npz", "--out", str(ds),
                 "--json"]) == 0
    capsys.readouterr()
    assert validate(ds)["ok"]
    keys = ["observation.state", "observation.root_pose", "observation.object_pose",
            "observation.object_velocity", "observation.environment_state",
            "observation.hand_state"]
    back = _episode(ds, 0, keys)
    # Joints by name: the permuted columns land back in the G1's order.
    np.testing.assert_allclose(back["observation.state"], src["observation.state"], atol=1e-6)
    np.testing.assert_allclose(back["observation.root_pose"], src["observation.root_pose"],
                               atol=1e-6)
    np.testing.assert_allclose(back["observation.object_pose"],
                               src["observation.object_pose"], atol=1e-6)
    np.testing.assert_allclose(back["observation.object_velocity"],
                               src["observation.object_velocity"], atol=1e-6)
    # Held all along in haul, but the file says nothing of the grip: open.
    assert back["observation.hand_state"].max() == 0.0
    env = environment_state({"root_pose": src["observation.root_pose"],
                             "object_pose": src["observation.object_pose"],
                             "object_vel": src["observation.object_velocity"],
                             "hands_closed": back["observation.hand_state"]})
    np.testing.assert_allclose(back["observation.environment_state"], env, atol=1e-5)
    he = json.loads((ds / "meta" / "haul_episodes.jsonl").read_text().splitlines()[0])
    assert he["object"] == "frame_body" and he["source_layout"] == "holosoma"

    again = tmp_path / "again"
    assert main(["dataset", "export", str(ds), "--format", "mjlab-npz", "--out",
                 str(again)]) == 0
    capsys.readouterr()
    z2 = np.load(sorted(again.glob("*.npz"))[0])
    for k in ("object_pos_w", "object_quat_w", "object_lin_vel_w", "object_ang_vel_w"):
        np.testing.assert_allclose(z2[k], h[k], atol=1e-6, err_msg=k)
    assert str(z2["object_name"]) == "frame_body"


def test_holosoma_npz_refusals(short_dataset, tmp_path, capsys):
    npz = tmp_path / "npz"
    assert main(["dataset", "export", str(short_dataset), "--format", "mjlab-npz",
                 "--out", str(npz)]) == 0
    first = sorted(npz.glob("*.npz"))[0]
    holo = tmp_path / "h.npz"
    _holosoma_npz(holo, short_dataset, first, perm=np.arange(g1.NUM_JOINTS))
    z = dict(np.load(holo))
    bad = tmp_path / "bad"
    bad.mkdir()
    cases = {
        "names.npz": (z | {"joint_names": z["joint_names"][:-1]},
                      "joint_pos has 36 columns; with 28 joint_names it must have 28"),
        "renamed.npz": (z | {"joint_names": np.array(["j"] + list(z["joint_names"][1:]))},
                        "joint_names lacks left_hip_pitch_joint"),
        "half_object.npz": ({k: v for k, v in z.items() if k != "object_quat_w"},
                            "has object_pos_w without object_quat_w"),
        "short_object.npz": (z | {"object_pos_w": z["object_pos_w"][:-1]},
                             "object_pos_w has shape"),
    }
    for name, (arrays, message) in cases.items():
        np.savez(bad / name, **arrays)
        assert main(["dataset", "import", str(bad / name), "--format", "mjlab-npz", "--out",
                     str(tmp_path / f"out_{name}")]) == 2
        err = capsys.readouterr().err
        assert message in err, (name, err)
        assert not (tmp_path / f"out_{name}").exists()
