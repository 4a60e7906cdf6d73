"""Ray casting against closed forms and an independent oracle (marching along the ray), and mesh files."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from tether.planners.meshes import MeshError, load_mesh
from tether.planners.scene import Box, Cylinder, Mesh, Plane, Scene, Sphere, directions_in_plane, rotation_z
from tether.planners.scene_settings import MeshSpec

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "scenes"


def _ray(origin: tuple[float, float, float], direction: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    d = np.array(direction, dtype=float)
    return np.array([origin], dtype=float), np.array([d / np.linalg.norm(d)])


def _distance(shape: object, origin: tuple[float, float, float], direction: tuple[float, float, float]) -> float:
    o, d = _ray(origin, direction)
    return float(shape.distances(o, d)[0])  # type: ignore[attr-defined]


# ----- closed forms ------------------------------------------------------------------------------------------


def test_box_distances() -> None:
    box = Box("b", np.array([5000.0, 0.0, 0.0]), np.array([1000.0, 2000.0, 500.0]))
    assert _distance(box, (0, 0, 0), (1, 0, 0)) == pytest.approx(4500.0)
    assert _distance(box, (0, 900, 200), (1, 0, 0)) == pytest.approx(4500.0)
    assert _distance(box, (0, 1001, 0), (1, 0, 0)) == math.inf  # passes beside it
    assert _distance(box, (5000, 0, 0), (0, 1, 0)) == pytest.approx(1000.0)  # from inside: its wall
    assert _distance(box, (0, 0, 0), (-1, 0, 0)) == math.inf  # behind the ray
    # A square turned 45° shows its corner: side s, the corner sits s/√2 from its centre.
    diamond = Box("d", np.array([3000.0, 0.0, 0.0]), np.array([1000.0, 1000.0, 1000.0]), math.radians(45))
    assert _distance(diamond, (0, 0, 0), (1, 0, 0)) == pytest.approx(3000.0 - 1000.0 / math.sqrt(2))


def test_sphere_distances() -> None:
    ball = Sphere("s", np.array([4000.0, 0.0, 0.0]), 500.0)
    assert _distance(ball, (0, 0, 0), (1, 0, 0)) == pytest.approx(3500.0)
    assert _distance(ball, (0, 300, 0), (1, 0, 0)) == pytest.approx(4000.0 - math.sqrt(500**2 - 300**2))
    assert _distance(ball, (0, 501, 0), (1, 0, 0)) == math.inf
    assert _distance(ball, (4000, 0, 0), (0, 0, 1)) == pytest.approx(500.0)
    # Aimed at the centre from an angle: the distance is the centre's minus the radius.
    assert _distance(ball, (0, -3000, 0), (4000, 3000, 0)) == pytest.approx(5000.0 - 500.0)


def test_cylinder_distances() -> None:
    pillar = Cylinder("c", np.array([3000.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), 250.0, 2000.0)
    assert _distance(pillar, (0, 0, 1000), (1, 0, 0)) == pytest.approx(2750.0)
    assert _distance(pillar, (0, 200, 1000), (1, 0, 0)) == pytest.approx(3000.0 - math.sqrt(250**2 - 200**2))
    assert _distance(pillar, (0, 0, 2001), (1, 0, 0)) == math.inf  # over the top
    assert _distance(pillar, (3100, 0, 2500), (0, 0, -1)) == pytest.approx(500.0)  # onto the top cap
    assert _distance(pillar, (3000, 0, -10), (0, 0, 1)) == pytest.approx(10.0)  # onto the bottom cap
    # Lying along x: the ray down its axis meets the cap, one across it the side.
    log = Cylinder("l", np.array([1000.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), 100.0, 500.0)
    assert _distance(log, (0, 0, 0), (1, 0, 0)) == pytest.approx(1000.0)
    assert _distance(log, (1200, 0, 1000), (0, 0, -1)) == pytest.approx(900.0)


def test_plane_distances() -> None:
    wall = Plane("w", np.array([6000.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]))
    for degrees in (0.0, 10.0, 45.0, 80.0):
        angle = math.radians(degrees)
        assert _distance(wall, (0, 0, 0), (math.cos(angle), math.sin(angle), 0)) == pytest.approx(
            6000.0 / math.cos(angle))
    assert _distance(wall, (0, 0, 0), (0, 1, 0)) == math.inf  # parallel
    assert _distance(wall, (0, 0, 0), (-1, 0, 0)) == math.inf  # facing away


def test_scene_reports_the_nearest_object_and_the_range_marker_on_a_miss() -> None:
    scene = Scene((Sphere("far", np.array([5000.0, 0.0, 0.0]), 100.0), Sphere("near", np.array([2000.0, 0, 0]), 100.0),
                   Box("side", np.array([0.0, 3000.0, 0.0]), np.array([100.0, 100.0, 100.0]))))
    origins = np.zeros((3, 3))
    hits = scene.cast(origins, directions_in_plane(np.array([0.0, math.pi / 2, math.pi])), 2500.0)
    assert hits.hit.tolist() == [True, False, False]
    assert hits.shape.tolist() == [1, -1, -1]
    assert hits.distance.tolist() == pytest.approx([1900.0, 2500.0, 2500.0])  # the box is out of range
    assert hits.point[0] == pytest.approx([1900.0, 0.0, 0.0])
    assert hits.point[2] == pytest.approx([-2500.0, 0.0, 0.0])
    empty = Scene(()).cast(origins, directions_in_plane(np.zeros(3)), 700.0)
    assert empty.hit.tolist() == [False] * 3 and empty.distance.tolist() == [700.0] * 3


# ----- an independent oracle: march along the ray and test "inside" -----------------------------------------

STEP_MM = 0.5
coords = st.floats(-2000.0, 2000.0, allow_nan=False)
sizes = st.floats(50.0, 1500.0)
unit = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(lambda v: sum(c * c for c in v) > 0.01)


def _marched(inside: object, origin: np.ndarray, direction: np.ndarray, limit: float = 6000.0) -> float:
    t = np.arange(0.0, limit, STEP_MM)
    points = origin + t[:, None] * direction
    mask = inside(points)  # type: ignore[operator]
    start_inside = bool(mask[0])
    change = np.flatnonzero(mask != start_inside)
    return float(t[change[0]]) if len(change) else math.inf


def _agree(shape: object, inside: object, origin: tuple[float, float, float], direction: tuple[float, float, float],
           ) -> None:
    o, d = _ray(origin, direction)
    got = float(shape.distances(o, d)[0])  # type: ignore[attr-defined]
    want = _marched(inside, o[0], d[0])
    assume(want > 2 * STEP_MM and got > 2 * STEP_MM)  # a ray starting on the surface may count it or not
    if math.isinf(want):
        # The march can step over a graze thinner than its step; a finer look must then find the cast's hit.
        if not math.isinf(got) and got < 6000.0 - STEP_MM:
            fine = o[0] + np.linspace(got - 1.0, got + 1.0, 4001)[:, None] * d[0]
            assert np.any(inside(fine)), f"cast hit at {got} where nothing is"  # type: ignore[operator]
    else:
        assert got == pytest.approx(want, abs=STEP_MM + 1e-6)


@settings(max_examples=60, deadline=None)
@given(st.tuples(coords, coords, coords), st.tuples(sizes, sizes, sizes), st.floats(-180, 180),
       st.tuples(coords, coords, coords), unit)
def test_box_agrees_with_marching(center: tuple[float, float, float], size: tuple[float, float, float], yaw: float,
                                  origin: tuple[float, float, float], direction: tuple[float, float, float]) -> None:
    c, s, turn = np.array(center), np.array(size), rotation_z(math.radians(yaw))
    box = Box("b", c, s, math.radians(yaw))
    _agree(box, lambda p: np.all(np.abs((p - c) @ turn) <= s / 2, axis=1), origin, direction)


@settings(max_examples=60, deadline=None)
@given(st.tuples(coords, coords, coords), sizes, st.tuples(coords, coords, coords), unit)
def test_sphere_agrees_with_marching(center: tuple[float, float, float], radius: float,
                                     origin: tuple[float, float, float], direction: tuple[float, float, float]) -> None:
    c = np.array(center)
    _agree(Sphere("s", c, radius), lambda p: np.linalg.norm(p - c, axis=1) <= radius, origin, direction)


@settings(max_examples=60, deadline=None)
@given(st.tuples(coords, coords, coords), unit, sizes, sizes, st.tuples(coords, coords, coords), unit)
def test_cylinder_agrees_with_marching(base: tuple[float, float, float], axis: tuple[float, float, float],
                                       radius: float, height: float, origin: tuple[float, float, float],
                                       direction: tuple[float, float, float]) -> None:
    b, a = np.array(base), np.array(axis) / np.linalg.norm(axis)

    def inside(p: np.ndarray) -> np.ndarray:
        h = (p - b) @ a
        perp = (p - b) - np.outer(h, a)
        return (h >= 0) & (h <= height) & (np.linalg.norm(perp, axis=1) <= radius)

    # A ray running inside a cap's plane only grazes the cap (measure zero): the march counts the plane as inside.
    o, d = _ray(origin, direction)
    along = float((o[0] - b) @ a)
    assume(abs(float(d[0] @ a)) > 1e-9 or min(abs(along), abs(along - height)) > 1e-6)
    _agree(Cylinder("c", b, a, radius, height), inside, origin, direction)


# ----- meshes ------------------------------------------------------------------------------------------------


def _binary_stl(path: Path, triangles: np.ndarray, header: bytes = b"solid looks like ascii but is binary") -> None:
    body = b"".join(struct.pack("<12fH", 0, 0, 0, *tri.ravel(), 0) for tri in triangles.astype(np.float32))
    path.write_bytes(header.ljust(80, b" ") + struct.pack("<I", len(triangles)) + body)


def _cube_obj(path: Path) -> None:
    corners = [(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)]
    quads = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    lines = [f"v {x} {y} {z}" for x, y, z in corners] + ["vt 0 0", "vn 0 0 1", "g cube", "usemtl none"]
    # Quads written with texture/normal indices, one with negative (relative) indices.
    lines += [" ".join(["f", *(f"{i}/1/1" for i in q)]) for q in quads[:-1]]
    lines.append("f " + " ".join(str(i - 9) for i in quads[-1]))
    path.write_text("\n".join(lines) + "\n")


def test_the_example_cube_and_its_binary_and_obj_twins_are_the_same_cube(tmp_path: Path) -> None:
    ascii_cube = load_mesh(EXAMPLES / "cube.stl")
    assert ascii_cube.shape == (12, 3, 3)
    _binary_stl(tmp_path / "cube.stl", ascii_cube)
    _cube_obj(tmp_path / "cube.obj")
    obj_cube = load_mesh(tmp_path / "cube.obj")
    assert obj_cube.shape == (12, 3, 3)  # 6 quads, split in two
    np.testing.assert_allclose(load_mesh(tmp_path / "cube.stl"), ascii_cube)
    for triangles in (ascii_cube, obj_cube):
        assert np.ptp(triangles.reshape(-1, 3), axis=0).tolist() == [1.0, 1.0, 1.0]


@settings(max_examples=80, deadline=None)
@given(st.tuples(coords, coords, coords), unit)
# Found by hypothesis: a ray through the middle of a face, on the diagonal its two triangles share.
@example((0.690231457521286, 0.690231457521286, 0.0), (0.690231457521286, 0.690231457521286, 0.0))
def test_a_mesh_cube_is_hit_where_the_box_is(origin: tuple[float, float, float],
                                            direction: tuple[float, float, float]) -> None:
    # The example cube, scaled to 1 m and moved: the same solid as a Box, so the same distances.
    triangles = load_mesh(EXAMPLES / "cube.stl") * 1000.0 + np.array([-200.0, 300.0, -500.0])
    mesh = Mesh("m", triangles)
    box = Box("b", np.array([300.0, 800.0, 0.0]), np.array([1000.0, 1000.0, 1000.0]))
    o, d = _ray(origin, direction)
    got, want = mesh.distances(o, d)[0], box.distances(o, d)[0]
    assert got == pytest.approx(want, rel=1e-9, abs=1e-6) or (math.isinf(got) and math.isinf(want))


def test_the_pyramid_obj_is_hit_on_its_slope() -> None:
    pyramid = Mesh("p", load_mesh(EXAMPLES / "pyramid.obj") * 1000.0)  # base 1 m square, apex 1 m up
    # From the -x side at height 250 mm: the face rises from x=0 to the apex at x=500: x = 125 at z = 250.
    assert _distance(pyramid, (-1000.0, 500.0, 250.0), (1, 0, 0)) == pytest.approx(1125.0)
    assert _distance(pyramid, (500.0, 500.0, 2000.0), (0, 0, -1)) == pytest.approx(1000.0)  # the apex


def test_many_rays_against_a_mesh_are_cast_in_blocks() -> None:
    rng = np.random.default_rng(7)
    triangles = load_mesh(EXAMPLES / "cube.stl") * 1000.0
    mesh, box = Mesh("m", triangles), Box("b", np.array([500.0, 500.0, 500.0]), np.array([1000.0] * 3))
    origins = rng.uniform(-3000, 3000, (40_000, 3))
    targets = rng.uniform(0, 1000, (40_000, 3))
    directions = (targets - origins) / np.linalg.norm(targets - origins, axis=1)[:, None]
    np.testing.assert_allclose(mesh.distances(origins, directions), box.distances(origins, directions), rtol=1e-9)


@pytest.mark.parametrize(("name", "text", "message"), [
    ("bad.stl", "solid x\n facet normal 0 0 1\n outer loop\n vertex 0 0 zero\n", r"bad\.stl:4: not a number"),
    ("short.stl", "solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nendloop\n",
     r"short\.stl:6: a facet has 2 vertices, not 3"),
    ("junk.stl", "this is not a mesh", r"neither an ASCII STL"),
    ("hole.obj", "v 0 0 0\nv 1 0 0\nf 1 2 3\n", r"hole\.obj:3: vertex 3 does not exist \(2 defined so far\)"),
    ("bad.obj", "v 0 0\n", r"bad\.obj:1: a vertex needs 3 numbers"),
    ("empty.obj", "# nothing\n", r"empty\.obj: no triangles"),
    ("model.ply", "ply\n", r"unknown mesh format"),
])
def test_broken_mesh_files_name_the_file_and_line(tmp_path: Path, name: str, text: str, message: str) -> None:
    (tmp_path / name).write_text(text)
    with pytest.raises(MeshError, match=message):
        load_mesh(tmp_path / name)


def test_a_mesh_in_settings_is_read_with_them_and_placed(tmp_path: Path) -> None:
    spec = MeshSpec(kind="mesh", path=str(EXAMPLES / "cube.stl"), scale=1000.0, yaw_deg=90.0,
                    offset_mm=(10.0, 0.0, 0.0))
    low = spec.shape("cube").triangles.reshape(-1, 3).min(axis=0)  # type: ignore[attr-defined]
    assert low == pytest.approx([10.0 - 1000.0, 0.0, 0.0])  # turned a quarter about z, then moved
    with pytest.raises(ValueError, match=r"missing\.stl: cannot read"):
        MeshSpec(kind="mesh", path=str(tmp_path / "missing.stl"))
