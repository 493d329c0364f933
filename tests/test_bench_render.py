"""``haul bench render``: its document holds every figure the camera-cost choice needs."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.slow


def test_bench_render_reports_rates_encode_and_shares():
    from datagen.demos.bench_render import FPS_CHOICES, bench_render

    doc = bench_render(sample=20)
    assert set(doc["images_per_s_one_core"]) == {"follow", "head"}
    assert all(v > 0 for v in doc["images_per_s_one_core"].values())
    shares = doc["render_share_by_fps"]
    assert list(shares) == [f"{f:g}" for f in FPS_CHOICES]
    # Rendering scales with the fps, encoding does not: shares fall with the fps.
    values = list(shares.values())
    assert all(0 < b <= a < 1 for a, b in zip(values, values[1:], strict=False))
    assert doc["encode_wall_s"] > 0 and doc["generation_wall_s"] > 0
