"""The viewer without a browser: episode store, scene nodes, controls, overlays,
plots, compare, CLI errors and the loopback binding."""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def store(short_dataset):
    from web.episode_store import EpisodeStore

    return EpisodeStore(short_dataset)


@pytest.fixture(scope="module")
def viewer(short_dataset):
    from web.app import Viewer
    from web.episode_store import EpisodeStore

    v = Viewer(EpisodeStore(short_dataset), compare=EpisodeStore(short_dataset), port=0)
    yield v
    v.close()


# -- episode store -------------------------------------------------------------
def test_store_reads_metadata_and_one_episode(store, short_dataset):
    import pyarrow.parquet as pq

    assert len(store) == 2
    s = store.summaries[1]
    assert s.object == "scaffold_frame" and s.mass == 3.0 and s.length > 100
    assert "walk" in s.task and "min_pelvis_height" in s.gates
    ep = store.load(1)
    full = pq.read_table(store.episode_file(1)).to_pandas()
    rows = full[full.episode_index == 1].sort_values("frame_index")
    assert ep.n_frames == len(rows) == s.length
    np.testing.assert_allclose(ep.joint_pos, np.stack(rows["observation.state"]), atol=1e-6)
    np.testing.assert_allclose(ep.root_pose, np.stack(rows["observation.root_pose"]), atol=1e-6)
    assert ep.get("observation.support_margin").shape == (s.length, 1)


@pytest.mark.parametrize("case", ["missing", "file", "not_dataset", "old_version"])
def test_store_rejects_bad_datasets(tmp_path, case):
    from web.episode_store import EpisodeStore
    from web.errors import ViewerError

    p = tmp_path / "ds"
    if case == "file":
        p.write_text("x")
    elif case == "not_dataset":
        p.mkdir()
    elif case == "old_version":
        (p / "meta").mkdir(parents=True)
        (p / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    with pytest.raises(ViewerError, match=str(p.name)):
        EpisodeStore(p)


def test_episode_out_of_range_is_a_clear_error(store):
    from web.errors import ViewerError

    with pytest.raises(ViewerError, match=r"episode 5 is out of range.*2 episodes \(0\.\.1\)"):
        store.load(5)
    with pytest.raises(ViewerError, match="out of range"):
        store.check_index(-1)


# -- scene ----------------------------------------------------------------------
def test_node_poses_equal_forward_kinematics(viewer, store):
    from datagen.sim.kinematics import body_poses, robot_body_names

    ep = store.load(0)
    viewer.load_episode(0)
    names = robot_body_names()
    assert viewer.robot.bodies == names
    for k in (0, ep.n_frames // 2, ep.n_frames - 1):
        viewer.set_frame(k)
        pos, quat = viewer.robot.poses()
        fk_pos, fk_quat = body_poses(ep.root_pose[k], ep.joint_pos[k])
        np.testing.assert_allclose(pos, fk_pos[0], atol=1e-5)
        # same rotation (q and -q are the same orientation)
        dots = np.abs(np.sum(quat * fk_quat[0], axis=1))
        np.testing.assert_allclose(dots, 1.0, atol=1e-5)
        obj = ep.get("observation.object_pose")[k]
        np.testing.assert_allclose(viewer.object.root.position, obj[:3], atol=1e-6)


def test_robot_meshes_are_the_models_visual_meshes():
    from datagen.sim.kinematics import robot_rig
    from web.robot_mesh import robot_meshes

    m = robot_rig().model
    visual = [g for g in range(m.ngeom) if m.geom_type[g] == 7 and m.geom_contype[g] == 0]
    parts = robot_meshes()
    assert sum(len(p.faces) for p in parts) == sum(int(m.mesh_facenum[m.geom_dataid[g]])
                                                  for g in visual)
    assert {p.body for p in parts} <= {m.body(i).name for i in range(m.nbody)}


def test_slider_drives_the_shown_frame(viewer):
    viewer.load_episode(0)
    viewer.gui["frame"].value = 123  # as a browser's slider would
    assert viewer.frame == 123
    pos, _ = viewer.robot.poses()
    np.testing.assert_allclose(pos, viewer.shown.traj.pos[123], atol=1e-5)
    assert "t = 2.46 s" in viewer.gui["time"].content
    viewer.set_frame(40)
    assert viewer.gui["frame"].value == 40
    viewer.step(1)
    assert viewer.frame == 41
    viewer.step(-2)
    assert viewer.frame == 39


def test_set_frame_out_of_range(viewer):
    from web.errors import ViewerError

    with pytest.raises(ViewerError, match="frame 100000 is out of range"):
        viewer.set_frame(100000)


def test_overlays_toggle(viewer):
    viewer.load_episode(0)
    viewer.set_frame(200)
    assert set(viewer.overlays) == {"grasp", "contacts", "balance", "trace", "saturation",
                                    "wrench"}
    for name, ov in viewer.overlays.items():
        # Stage-1 demonstrations have no wrist loads to draw.
        assert ov.available == (name != "wrench"), name
        viewer.set_overlay(name, False)
        assert not ov.root.visible
        viewer.set_overlay(name, True)
        assert ov.root.visible
        assert viewer.gui[f"overlay:{name}"].value is True
    bal = viewer.overlays["balance"]
    ep = viewer.shown.ep
    np.testing.assert_allclose(bal.com.position, ep.get("observation.com")[200], atol=1e-6)
    assert bal.margin == pytest.approx(float(ep.get("observation.support_margin")[200, 0]))
    assert len(bal.polygon_xy) >= 3
    hp = ep.get("observation.hand_poses")[200]
    np.testing.assert_allclose(viewer.overlays["grasp"].palms[0].position, hp[:3], atol=1e-6)
    viewer.object.show_hulls = False
    viewer.gui["hulls"].value = True
    assert viewer.object.hulls.visible


def test_overlay_updates_resume_after_toggle(viewer):
    viewer.load_episode(0)
    viewer.set_overlay("balance", False)
    viewer.set_frame(300)
    viewer.set_overlay("balance", True)
    com = viewer.shown.ep.get("observation.com")[300]
    np.testing.assert_allclose(viewer.overlays["balance"].com.position, com, atol=1e-6)


def test_saturation_highlights_joints_near_their_limit(viewer):
    from datagen.sim import g1
    from web.episode_store import Episode

    ep = viewer.store.load(0)
    tau = ep.arrays["observation.effort"].copy()
    j = g1.JOINT_NAMES.index("left_wrist_pitch_joint")
    tau[10, j] = g1.actuator_constants().effort_limit[j]
    fake = Episode(0, ep.fps, {**ep.arrays, "observation.effort": tau}, ep.meta)
    viewer.show_episode(fake)
    viewer.set_frame(10)
    sat = viewer.overlays["saturation"]
    assert "left_wrist_pitch_joint" in sat.saturated
    assert sat.balls.batched_scales[j] > 0
    viewer.load_episode(0)


def test_wrist_loads_are_drawn_and_plotted(viewer):
    from web.episode_store import Episode
    from web.overlays import FORCE_SCALE

    ep = viewer.store.load(0)
    n = ep.n_frames
    wrench = np.zeros((n, 12))
    wrench[:, 2] = wrench[:, 8] = 9.81  # each hand holds 1 kg of a 2-kg object
    wrench[:, 3] = 1.5  # left torque about x
    fake = Episode(0, ep.fps, {**ep.arrays, "observation.wrist_wrench": wrench},
                   {**ep.meta, "simulated_mass": 2.0})
    viewer.show_episode(fake)
    viewer.set_overlay("wrench", True)
    viewer.set_frame(10)
    ov = viewer.overlays["wrench"]
    assert ov.available
    palms = ep.get("observation.hand_poses")[10].reshape(2, 7)[:, :3]
    force = np.asarray(ov.force.points)
    # Per hand: the shaft from the palm to the tip, then two head strokes.
    np.testing.assert_allclose(force[0], [palms[0], palms[0] + [0, 0, 9.81 * FORCE_SCALE]],
                               atol=1e-5)
    np.testing.assert_allclose(force[3, 1] - force[3, 0], [0, 0, 9.81 * FORCE_SCALE], atol=1e-5)
    assert np.linalg.norm(np.asarray(ov.torque.points)[3, 1] - palms[1]) < 1e-5
    plot = next(p for p in viewer.plots if p.spec.key == "wrist_wrench")
    vals = {s.label: s.values for s in plot.spec.series}
    assert vals["both hands' vertical force (N)"][10] == pytest.approx(2 * 9.81)
    assert vals["object weight (N)"][10] == pytest.approx(2 * 9.81)
    viewer.load_episode(0)


def test_stands_are_drawn_for_pick_and_place(viewer):
    from web.episode_store import Episode

    ep = viewer.store.load(0)
    stands = [{"name": "stand_pick", "top_center": [1.0, 0.5, 0.3], "half_size": [0.05, 0.35],
               "yaw": 0.4}]
    viewer.show_episode(Episode(0, ep.fps, ep.arrays, {**ep.meta, "stands": stands}))
    names = viewer.static.stand_names
    assert "/stands/stand_pick/top" in names and len(names) == 5
    viewer.load_episode(0)
    assert viewer.static.stand_names == []


def test_plots_cursor_follows_the_timeline(viewer):
    viewer.load_episode(1)
    keys = [p.spec.key for p in viewer.plots]
    for k in ("object_rpy", "palm_error", "support_margin", "torque_ratio", "joint_torque",
              "gates", "compare"):
        assert k in keys
    viewer.set_frame(250)
    for p in viewer.plots:
        cursor = p.handle.data[-1]
        assert int(np.argmax(cursor)) == p.frame_to_index(250)
        assert len(p.handle.data) == len(p.spec.series) + 2
    rpy = viewer.plots[keys.index("object_rpy")].ys
    assert max(np.ptp(y) for y in rpy) < 90  # held in the hands: small angles


def test_object_rpy_is_relative_to_the_heading():
    from datagen.sim.rotations import euler_xyz_to_quat, quat_mul, yaw_quat
    from web.episode_store import Episode
    from web.plots import object_rpy_in_heading

    yaw = np.linspace(0, 1.0, 5)
    root = np.zeros((5, 7))
    # The pelvis sways (roll 0.1, pitch -0.15 rad); the heading frame ignores it.
    root[:, 3:] = euler_xyz_to_quat(np.stack([np.full(5, 0.1), np.full(5, -0.15), yaw], 1))
    rel = np.array([np.cos(0.1), np.sin(0.1), 0, 0])  # roll 0.2 rad in the heading frame
    obj = np.zeros((5, 7))
    obj[:, 3:] = quat_mul(yaw_quat(yaw), np.broadcast_to(rel, (5, 4)))
    ep = Episode(0, 50.0, {"observation.root_pose": root, "observation.state": np.zeros((5, 29)),
                           "observation.object_pose": obj})
    rpy = object_rpy_in_heading(ep)
    np.testing.assert_allclose(rpy[:, 0], np.degrees(0.2), atol=1e-6)
    np.testing.assert_allclose(rpy[:, 1:], 0.0, atol=1e-6)


def test_compare_draws_a_ghost(viewer):
    viewer.load_episode(0)
    viewer.set_frame(100)
    assert viewer.ghost_robot is not None
    gpos, _ = viewer.ghost_robot.poses()
    pos, _ = viewer.robot.poses()
    np.testing.assert_allclose(gpos, pos, atol=1e-6)  # same dataset compared with itself
    diff = [p for p in viewer.plots if p.spec.key == "compare"][0]
    assert all(np.allclose(y, 0, atol=1e-6) for y in diff.ys)
    viewer.gui["ghost"].value = False
    assert not viewer.ghost_robot.visible
    viewer.gui["ghost"].value = True


def test_episode_picker_and_lazy_loading(viewer, monkeypatch):
    calls = []
    orig = type(viewer.store).load

    def counting(self, i):
        calls.append(i)
        return orig(self, i)

    monkeypatch.setattr(type(viewer.store), "load", counting)
    label = viewer.store.summaries[1].label(viewer.store.fps)
    assert label.startswith("#1 scaffold_frame 3 kg")
    viewer.gui["episode"].value = label
    assert viewer.episode_index == 1 and viewer.frame == 0
    assert calls == [1, 1]  # the episode and its compared twin, nothing else
    assert "nominal mass 3 kg" in viewer.gui["info"].content


def test_playback_keeps_real_time(viewer):
    viewer.load_episode(0)
    viewer.set_speed(2.0)
    viewer.play()
    time.sleep(1.3)
    viewer.pause()
    shown = viewer.frame
    assert 90 <= shown <= 140  # 1.3 s at 100 frames/s
    assert viewer.stats.target_fps == 0.0 and "paused" in viewer.gui["status"].content
    viewer.set_speed(1.0)
    from web.errors import ViewerError

    with pytest.raises(ViewerError, match="0.25x"):
        viewer.set_speed(10.0)


def test_playback_stops_at_the_end_without_loop(viewer):
    viewer.load_episode(0)
    viewer.gui["loop"].value = False
    viewer.set_frame(viewer.n_frames - 5)
    viewer.play()
    time.sleep(0.5)
    assert not viewer.playing and viewer.frame == viewer.n_frames - 1
    viewer.gui["loop"].value = True


def test_follow_camera_toggle(viewer):
    viewer.gui["follow"].value = True
    assert viewer.follow
    viewer.set_frame(10)
    viewer.gui["follow"].value = False
    assert not viewer.follow


# -- command line -------------------------------------------------------------
def _run_cli(argv, capsys):
    from datagen.cli import main

    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_bad_inputs_are_one_line_errors(tmp_path, short_dataset, capsys):
    rc, _, err = _run_cli(["view", str(tmp_path / "nope")], capsys)
    assert rc == 2 and err.startswith("haul: dataset") and err.count("\n") == 1
    rc, _, err = _run_cli(["view", str(short_dataset), "--episode", "7"], capsys)
    assert rc == 2 and "episode 7 is out of range" in err and "Traceback" not in err
    rc, _, err = _run_cli(["view", str(short_dataset), "--host", "no-such-host.invalid"], capsys)
    assert rc == 2 and "--host" in err
    rc, _, err = _run_cli(["view", str(short_dataset), "--port", "70000"], capsys)
    assert rc == 2 and "--port 70000" in err
    bad = tmp_path / "bad"
    shutil.copytree(short_dataset / "meta", bad / "meta")
    rc, _, err = _run_cli(["view", str(bad)], capsys)
    assert rc == 2 and "data file" in err


def test_cli_busy_port_moves_on_and_says_so(short_dataset, capsys):
    from datagen.cli.view import run

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        args = argparse.Namespace(dir=str(short_dataset), host="127.0.0.1", port=port,
                                  episode=1, compare=None)
        seen = []
        assert run(args, ready=lambda v: seen.append(v.port) or True) == 0
    out = capsys.readouterr().out
    assert seen and seen[0] != port
    assert f"port {port} is busy; serving on port {seen[0]} instead" in out
    assert f"http://127.0.0.1:{seen[0]}" in out


def test_generate_does_not_import_viser():
    code = ("import sys; from datagen.cli import build_parser; p = build_parser(); "
            "p.parse_args(['generate', '--episodes', '1']); "
            "print('viser' in sys.modules, 'web.app' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    assert out.split() == ["False", "False"]


# -- binding --------------------------------------------------------------------
def _non_loopback_ipv4() -> str | None:
    cands = []
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("10.255.255.255", 1))  # no packet is sent
            cands.append(s.getsockname()[0])
    except OSError:
        pass
    try:
        cands += socket.gethostbyname_ex(socket.gethostname())[2]
    except OSError:
        pass
    try:
        out = subprocess.run(["hostname", "-I"], capture_output=True, text=True).stdout
        cands += out.split()
    except OSError:
        pass
    for c in cands:
        if "." in c and not c.startswith("127.") and c != "0.0.0.0":
            return c
    return None


def test_default_server_is_loopback_only(viewer):
    ip = _non_loopback_ipv4()
    if ip is None:
        pytest.skip("this machine has no non-loopback IPv4 address to test against")
    port = viewer.port
    with socket.create_connection(("127.0.0.1", port), timeout=2):
        pass  # reachable on loopback
    with pytest.raises(OSError), socket.create_connection((ip, port), timeout=2):
        pass


def test_readme_documents_the_command():
    text = (ROOT / "web" / "README.md").read_text()
    assert "haul view" in text and "--compare" in text


def test_episode_table_lists_every_episode(viewer):
    table = viewer.gui["table"].content
    lines = [ln for ln in table.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    assert len(lines) == len(viewer.store)
    assert "min_pelvis_height" in table and "walk 1.2 m forward" in lines[0]
