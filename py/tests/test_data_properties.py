"""Property tests (hypothesis) of the generator: for any config, seed and sample, the ground
truth it returns (``depth``, ``valid``) is what its own record of the sample implies,
re-derived here independently with matplotlib's point-in-polygon test and a painter's
algorithm (farthest polygon first)."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from matplotlib.path import Path as PolygonPath

from asternav import data, optics

# Pixel centres closer than this to a polygon edge may be decided either way: the two
# point-in-polygon tests round differently there.
EDGE_TOLERANCE_PX = 1e-6


@st.composite
def configs(draw: st.DrawFn) -> dict[str, Any]:
    """Generator configs over the ranges that shape the ground truth: frame size, polygon
    count, size, shape and depth, the far background; the randomisations that change only
    the image (soft edges, crops, flips, noise) are drawn too, as they must not matter."""
    fewest = draw(st.integers(0, 6))
    smallest = draw(st.floats(0.05, 1.5))
    return data.synth_config(
        "default",
        width_px=draw(st.integers(4, 96)),
        height_px=draw(st.integers(4, 72)),
        polygon_count=[fewest, draw(st.integers(fewest, 10))],
        vertex_count=[3, draw(st.integers(3, 12))],
        polygon_size_frac=[smallest, draw(st.floats(smallest, 3.0))],
        concave_prob=draw(st.floats(0.0, 1.0)),
        background_far_prob=draw(st.floats(0.0, 1.0)),
        continuous_depth_prob=draw(st.floats(0.0, 1.0)),
        soft_edge_px=[0.0, draw(st.floats(0.0, 4.0))],
        random_crop=draw(st.booleans()),
    )


def polygon_mask(vertices: npt.NDArray[np.float64], height: int, width: int) -> Any:
    """Pixel centres (integer coordinates) inside the polygon, by matplotlib."""
    yy, xx = np.mgrid[0:height, 0:width]
    centres = np.column_stack([xx.ravel(), yy.ravel()]).astype(np.float64)
    return PolygonPath(vertices).contains_points(centres).reshape(height, width)


def edge_distance_px(vertices: npt.NDArray[np.float64], x: float, y: float) -> float:
    """Distance from (x, y) to the polygon's outline."""
    a = vertices
    b = np.roll(vertices, -1, axis=0)
    ab = b - a
    lengths_sq = np.maximum((ab**2).sum(axis=1), 1e-300)
    t = np.clip(((np.array([x, y]) - a) * ab).sum(axis=1) / lengths_sq, 0.0, 1.0)
    nearest = a + t[:, None] * ab
    return float(np.sqrt(((nearest - [x, y]) ** 2).sum(axis=1)).min())


def check_sample(
    depth: npt.NDArray[np.float32],
    valid: npt.NDArray[np.bool_],
    record: dict[str, Any],
    bank_depths_m: list[float],
) -> None:
    height, width = depth.shape
    background = record["background"]
    polygons = record["polygons"]
    # The record's own promises: nearest polygon first, depths inside the bank's range.
    polygon_depths = [p["depth_m"] for p in polygons]
    assert polygon_depths == sorted(polygon_depths)
    for layer in [*polygons, *([] if background["far"] else [background])]:
        assert not (layer is not background and layer["far"]), "a far polygon"
        plane = layer["plane"]
        low = np.float32(bank_depths_m[plane])
        high = np.float32(bank_depths_m[min(plane + 1, len(bank_depths_m) - 1)])
        depth_m = np.float32(layer["depth_m"])
        if layer["blend_t"] == 0:
            assert depth_m == low
        else:
            assert low <= depth_m <= high
    # An independent painter: background, then polygons farthest first.
    expected = np.full(
        (height, width),
        data.FAR_DEPTH_M if background["far"] else background["depth_m"],
        dtype=np.float32,
    )
    expected_valid = np.full((height, width), not background["far"])
    outlines = []
    for layer in sorted(polygons, key=lambda p: -p["depth_m"]):
        start, count = layer["vertex_start"], layer["vertex_count"]
        vertices = np.asarray(record["vertices_px"][start : start + count], dtype=np.float64)
        assert len(vertices) >= 3
        outlines.append(vertices)
        inside = polygon_mask(vertices, height, width)
        expected[inside] = layer["depth_m"]
        expected_valid |= inside
    np.testing.assert_array_equal(valid, depth != data.FAR_DEPTH_M)
    wrong = np.nonzero((expected != depth) | (expected_valid != valid))
    for row, column in zip(*wrong, strict=True):
        distance = min(edge_distance_px(v, float(column), float(row)) for v in outlines)
        assert distance < EDGE_TOLERANCE_PX, (
            f"pixel ({row}, {column}) is {depth[row, column]} m, expected "
            f"{expected[row, column]} m, {distance:.3g} px from the nearest edge"
        )


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    config=configs(),
    seed=st.integers(0, 2**63 - 1),
    start=st.integers(0, 2**40),
    count=st.integers(1, 3),
)
def test_ground_truth_matches_the_recorded_layers(
    small_bank: optics.Bank, config: dict[str, Any], seed: int, start: int, count: int
) -> None:
    generator = data.Generator(small_bank, config)
    batch = generator.generate(seed=seed, start=start, count=count, records=True)
    assert batch["depth"].shape == (count, 1, config["height_px"], config["width_px"])
    for depth, valid, record in zip(
        batch["depth"][:, 0], batch["valid"][:, 0], batch["records"], strict=True
    ):
        check_sample(depth, valid, record, generator.depths_m)
