"""``haul view --object``: a build held by the standing robot, grasp frames on its palms."""

from __future__ import annotations

import argparse
import socket

import numpy as np
import pytest

from objects import build_object


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_build_view_shows_grasps_on_the_palms_at_the_carry_pose():
    from web.build_view import BuildViewer

    b = build_object("walk_board")
    v = BuildViewer(b.dir, port=_free_port())
    try:
        assert v.carry.ik_position_error < 0.02
        hands = np.asarray(b.carry_pose["hands"])
        mid = (v.carry.palm_targets["left"][:3, 3] + v.carry.palm_targets["right"][:3, 3]) / 2
        np.testing.assert_allclose(mid, hands, atol=1e-9)
        np.testing.assert_allclose(v.grasp_nodes["left"].position,
                                   v.carry.palm_targets["left"][:3, 3], atol=1e-6)
        np.testing.assert_allclose(v.object.root.position, v.carry.object_pose[:3], atol=1e-6)
        assert "carry pose" in v.markdown.content
        assert v.summary()["object"] == "walk_board"
    finally:
        v.close()


def test_view_needs_a_dataset_or_an_object(capsys):
    from datagen.cli.view import run

    args = argparse.Namespace(dir=None, object=None, host="127.0.0.1", port=0, episode=0,
                              compare=None)
    from web.errors import ViewerError

    with pytest.raises(ViewerError, match="dataset folder or --object"):
        run(args)
