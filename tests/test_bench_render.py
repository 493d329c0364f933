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
    assert list(shares) == list(doc["by_fps"]) == [f"{f:g}" for f in FPS_CHOICES]
    assert all(0 < v < 1 for v in shares.values())
    assert all(row["encode_cpu_s"] > 0 for row in doc["by_fps"].values())
    # Rendering scales with the fps: the data rate costs more than the lowest rate.
    assert shares["50"] > shares[f"{FPS_CHOICES[-1]:g}"]
    best = doc["highest_fps_within_bound"]
    within = [f for f in FPS_CHOICES if shares[f"{f:g}"] <= doc["share_bound"]]
    assert best == (within[0] if within else None)
    assert doc["generation_cpu_s"] > 0 and doc["generation_wall_s"] > 0
