"""dipole_rs.render_preview: the picture itself is opened and checked, and CLI --preview."""

import builtins
import os

import numpy as np
import pytest
from PIL import Image

import dipole_rs
from dipole_rs.cli import main
from dipole_rs.preview import FACING_AWAY, LOW_CONFIDENCE

from conftest import fibonacci_sphere


@pytest.fixture(scope="module")
def sphere():
    return fibonacci_sphere(4000)


def _pixels(path):
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"), dtype=np.float64) / 255


def _centre(pixels, box, share=0.3):
    """The middle `share` of a panel box (left, top, right, bottom): well inside the sphere."""
    left, top, right, bottom = box
    cx, cy, hw, hh = (left + right) / 2, (top + bottom) / 2, (right - left) * share / 2, (bottom - top) * share / 2
    return pixels[int(cy - hh):int(cy + hh), int(cx - hw):int(cx + hw)]


def _near(pixels, colour, tolerance=0.12):
    return np.all(np.abs(pixels - np.asarray(colour)) < tolerance, axis=-1)


def test_outward_sphere_is_bright_inward_is_dark(tmp_path, sphere):
    points, normals = sphere
    good = dipole_rs.render_preview(points, normals, tmp_path / "outward.png")
    bad = dipole_rs.render_preview(points, -normals, tmp_path / "inward.png")
    outward, inward = _pixels(good.path), _pixels(bad.path)
    assert outward.shape == inward.shape == (1000, 1200, 3)
    assert len(good.panels) == 4
    for (name, box), (_, box_inward) in zip(good.panels, bad.panels):
        assert box == box_inward
        lit, dark = _centre(outward, box), _centre(inward, box)
        # Outward normals face every camera: lit, no facing-away colour in the middle.
        assert lit.mean() > 0.55, name
        assert _near(lit, FACING_AWAY).mean() < 0.01, name
        # Inward normals face away from every camera: the middle is the facing-away colour.
        assert _near(dark, FACING_AWAY).mean() > 0.9, name
        assert dark.mean() < 0.3, name


def test_half_flipped_sphere_shows_where(tmp_path, sphere):
    points, normals = sphere
    flipped = np.where((points[:, 0] > 0)[:, None], -normals, normals)
    info = dipole_rs.render_preview(points, flipped, tmp_path / "half.png", views=("front",))
    pixels = _pixels(info.path)
    (_, (left, top, right, bottom)), = info.panels
    middle_row = pixels[(top + bottom) // 2, left:right]
    width = right - left
    left_half, right_half = middle_row[int(width * 0.15):int(width * 0.45)], middle_row[int(width * 0.55):int(width * 0.85)]
    # The front view looks along -z: +x is on the right, where the normals point inward.
    assert _near(left_half, FACING_AWAY).mean() < 0.05
    assert _near(right_half, FACING_AWAY).mean() > 0.9


def test_low_confidence_points_are_marked(tmp_path, sphere):
    points, normals = sphere
    confidence = np.where(points[:, 2] > 0.8, 0.1, 0.95)  # a cap around +z
    marked = dipole_rs.render_preview(points, normals, tmp_path / "marked.png", confidence=confidence)
    plain = dipole_rs.render_preview(points, normals, tmp_path / "plain.png")
    assert marked.low_confidence == int((points[:, 2] > 0.8).sum()) and plain.low_confidence == 0
    marked_pixels, plain_pixels = _pixels(marked.path), _pixels(plain.path)
    boxes = dict(marked.panels)
    front = _centre(marked_pixels, boxes["front"], 0.2)  # the cap faces the front camera
    assert _near(front, LOW_CONFIDENCE).mean() > 0.9
    left, top, right, bottom = boxes["side"]  # seen from +x (y up), +z is on the left
    columns = _near(marked_pixels[top:bottom, left:right], LOW_CONFIDENCE).any(axis=0)
    third = (right - left) // 3
    assert columns[:third].any() and not columns[-third:].any()
    panels_only = [marked_pixels[t:b, l:r] for _, (l, t, r, b) in plain.panels]
    assert sum(_near(p, LOW_CONFIDENCE).sum() for p in panels_only) > 1000
    assert not _near(plain_pixels, LOW_CONFIDENCE).any()
    # A higher threshold marks more points.
    more = dipole_rs.render_preview(points, normals, tmp_path / "more.png", confidence=confidence, threshold=0.99)
    assert more.low_confidence == len(points)


def test_panels_are_laid_out_and_filled(tmp_path, sphere):
    points, normals = sphere
    views = ("front", "back", "side", "left", "top", "oblique")
    info = dipole_rs.render_preview(points, normals, tmp_path / "six.png", views=views, size=(1500, 1000))
    pixels = _pixels(info.path)
    assert pixels.shape == (1000, 1500, 3)
    assert [name for name, _ in info.panels] == list(views)
    boxes = [box for _, box in info.panels]
    assert len({(l, t) for l, t, _, _ in boxes}) == 6  # six distinct places (3 x 2)
    background = np.all(pixels > 0.97, axis=-1)
    for left, top, right, bottom in boxes:
        assert not background[top:bottom, left:right].all()  # something is drawn in each
        assert (~background[top:bottom, left:right]).mean() > 0.3
    # Between the two rows of panels there is nothing but background.
    first_row_bottom = max(b for _, t, _, b in boxes if t == min(t2 for _, t2, _, _ in boxes))
    second_row_top = min(t for _, t, _, _ in boxes if t > first_row_bottom - 1)
    assert second_row_top > first_row_bottom
    gap = background[first_row_bottom + 2:second_row_top - 20]  # leave out the panel titles
    if gap.size:
        assert gap.all()
    one = dipole_rs.render_preview(points, normals, tmp_path / "one.png", views=[(0, 0, 1)])
    assert len(one.panels) == 1


def test_subsampling_is_deterministic(tmp_path, sphere):
    points, normals = sphere
    confidence = np.where(np.arange(len(points)) % 100 == 0, 0.0, 1.0)
    a = dipole_rs.render_preview(points, normals, tmp_path / "a.png", confidence=confidence, max_points=1000)
    b = dipole_rs.render_preview(points, normals, tmp_path / "b.png", confidence=confidence, max_points=1000)
    assert a.drawn == 1000 and a.low_confidence == 40
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()


def test_accepts_open3d_like_cloud(tmp_path, sphere):
    points, normals = sphere

    class FakeOpen3DCloud:
        def __init__(self):
            self.points, self.normals = points, normals

        def has_normals(self):
            return True

    info = dipole_rs.render_preview(FakeOpen3DCloud(), None, tmp_path / "o3d.png")
    assert info.drawn == len(points)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"normals": None}, ValueError, "needs normals"),
        ({"path": "{tmp}/out.jpg"}, ValueError, "must end in .png"),
        ({"path": "{tmp}/missing/out.png"}, FileNotFoundError, "directory does not exist"),
        ({"confidence": np.ones(10)}, ValueError, r"confidence must have shape \(4000,\)"),
        ({"confidence": np.full(4000, 1.5)}, ValueError, r"confidence must lie in \[0, 1\]: 4000"),
        ({"threshold": 2}, ValueError, r"threshold must be in \[0, 1\]"),
        ({"views": ("front", "under")}, ValueError, "unknown view 'under'"),
        ({"views": "front"}, TypeError, "views must be a non-empty sequence"),
        ({"views": ()}, TypeError, "views must be a non-empty sequence"),
        ({"views": [(0, 0, 0)]}, ValueError, "must not be zero"),
        ({"views": [("mine", (0, 0, 0))]}, ValueError, "must not be zero"),
        ({"views": [("mine", (0, 0, 1), (0, 0, 2))]}, ValueError, "screen up must not lie along its direction"),
        ({"views": [("mine", (0, 0, 1), (0, 1))]}, ValueError, "screen up"),
        ({"size": (100, 100)}, ValueError, "200-8000 pixels"),
        ({"size": "big"}, TypeError, "size must be"),
        ({"max_points": 0}, ValueError, "max_points must be >= 1"),
        ({"title": 3}, TypeError, "title must be a string"),
    ],
)
def test_bad_arguments(tmp_path, sphere, kwargs, error, message):
    points, normals = sphere
    arguments = {"normals": normals, "path": str(tmp_path / "out.png")}
    arguments.update({key: value.format(tmp=tmp_path) if isinstance(value, str) and key == "path" else value
                      for key, value in kwargs.items()})
    with pytest.raises(error, match=message):
        dipole_rs.render_preview(points, arguments.pop("normals"), arguments.pop("path"), **arguments)
    assert not (tmp_path / "out.png").exists()


def test_bad_points(tmp_path, sphere):
    points, normals = sphere
    bad = normals.copy()
    bad[11] = np.nan
    with pytest.raises(ValueError, match="the first is index 11"):
        dipole_rs.render_preview(points, bad, tmp_path / "x.png")
    with pytest.raises(ValueError, match="at least one point"):
        dipole_rs.render_preview(np.zeros((0, 3)), np.zeros((0, 3)), tmp_path / "x.png")


@pytest.fixture
def no_matplotlib(monkeypatch):
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ImportError("No module named 'matplotlib'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)


def test_missing_matplotlib_names_the_extra(tmp_path, sphere, no_matplotlib):
    points, normals = sphere
    with pytest.raises(ImportError, match=r'pip install "dipole-rs\[preview\]"'):
        dipole_rs.render_preview(points, normals, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_failed_write_leaves_no_file(tmp_path, sphere, monkeypatch):
    from matplotlib.figure import Figure

    def failing_savefig(self, file, **kwargs):
        file.write(b"\x89PNG\r\n")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", failing_savefig)
    target = tmp_path / "x.png"
    target.write_bytes(b"old picture")
    with pytest.raises(OSError, match="No space left"):
        dipole_rs.render_preview(*sphere, target)
    assert target.read_bytes() == b"old picture"  # the old file is untouched
    assert os.listdir(tmp_path) == ["x.png"]


def test_cli_preview(tmp_path, sphere, capsys):
    from dipole_rs.io import write_point_cloud

    points, _ = sphere
    source = tmp_path / "sphere.ply"
    write_point_cloud(source, points, None)
    out = tmp_path / "sphere.png"
    assert main([str(source), "--no-network", "--preview", str(out), "-q"]) == 0
    pixels = _pixels(out)
    assert pixels.shape == (1000, 1200, 3)
    assert _near(pixels, FACING_AWAY).mean() < 0.01  # oriented outward: nothing faces away
    assert (~np.all(pixels > 0.97, axis=-1)).mean() > 0.2
    assert main([str(source), "--preview", str(tmp_path / "x.jpg"), "-q"]) == 2
    assert "--preview" in capsys.readouterr().err and not (tmp_path / "x.jpg").exists()


def test_cli_preview_without_matplotlib(tmp_path, sphere, capsys, no_matplotlib):
    from dipole_rs.io import write_point_cloud

    source = tmp_path / "sphere.ply"
    write_point_cloud(source, sphere[0][:500], None)
    assert main([str(source), "--preview", str(tmp_path / "p.png"), "-q"]) == 2
    assert 'pip install "dipole-rs[preview]"' in capsys.readouterr().err
    assert os.listdir(tmp_path) == ["sphere.ply"]


@pytest.mark.parametrize("points", [np.zeros((1, 3)), np.zeros((5, 3)), np.c_[np.linspace(0, 1, 50), np.zeros((50, 2))]])
def test_degenerate_clouds_still_draw(tmp_path, points):
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    info = dipole_rs.render_preview(points, normals, tmp_path / "d.png")
    assert info.drawn == len(points)
    pixels = _pixels(info.path)
    assert (~np.all(pixels > 0.97, axis=-1)).any()


def test_cli_preview_of_a_frame_looks_from_its_sensor(tmp_path):
    # An RGB-D frame (its VIEWPOINT the camera at the origin, looking along +z) faces its
    # camera: the default views look along the axes, and from +z the frame is seen from behind.
    from pathlib import Path

    source = Path(__file__).resolve().parents[1] / "data" / "real" / "table_crop.pcd"
    out = tmp_path / "frame.png"
    assert main([str(source), "-o", str(tmp_path / "frame.ply"), "--no-network", "--preview", str(out), "-q"]) == 0
    sensor = _pixels(out)
    from dipole_rs.io import read_point_cloud

    oriented = read_point_cloud(tmp_path / "frame.ply")
    default = dipole_rs.render_preview(oriented.points, oriented.normals, tmp_path / "default.png")
    behind = _pixels(default.path)
    drawn = ~np.all(sensor > 0.97, axis=-1)
    # From the sensor nearly everything drawn faces the camera; from the default views most faces away.
    assert _near(sensor, FACING_AWAY)[drawn].mean() < 0.05
    assert _near(behind, FACING_AWAY)[~np.all(behind > 0.97, axis=-1)].mean() > 0.3
    from dipole_rs.preview import sensor_views

    views = sensor_views(oriented.points, oriented.normals, viewpoint=(0.0, 0.0, 0.0))
    assert [label for label, *_ in views] == ["sensor", "sensor, 40° left", "sensor, 40° right", "sensor, 40° up"]
    ray = -oriented.points / np.linalg.norm(oriented.points, axis=1, keepdims=True)
    expected = ray.mean(axis=0) / np.linalg.norm(ray.mean(axis=0))
    np.testing.assert_allclose(views[0][1], expected, atol=1e-12)
    for _, direction, screen_up in views[1:]:
        assert np.degrees(np.arccos(np.clip(direction @ views[0][1], -1, 1))) == pytest.approx(40.0)
        assert abs(direction @ screen_up) < 1e-12
    # The frame is in camera coordinates (y down): screen up is -y, where its table top faces.
    assert views[0][2][1] < -0.99
    assert sensor_views(oriented.points, viewpoint=(0.0, 0.0, 0.0))[0][2][1] > 0.99  # (without normals: y up)
    label, direction, _ = sensor_views(oriented.points, up=(0, 0, 2))[0]
    assert label == "above" and direction == pytest.approx(np.array([0.0, 0.0, 1.0]))
    assert sensor_views(oriented.points) == ["front", "side", "top", "oblique"]


def test_a_room_scanned_from_inside_is_seen_in_section(tmp_path):
    # Seen from outside, a room's walls and ceiling, facing its scanner inside, all face away;
    # cut at the scanner, each view shows the room's far half from inside.
    from dipole_rs import captures
    from dipole_rs.preview import SURROUNDED_VIEWS, sensor_views

    scan = captures.terrestrial_scan(captures.room_scene(seed=2), (0.5, 0.3, 1.4), step_deg=1.5, seed=2)
    views = sensor_views(scan.points, scan.normals, viewpoint=(0.0, 0.0, 0.0))
    assert views == list(SURROUNDED_VIEWS) and views[0] == "panorama"
    views = views[1:]  # the panorama: below
    cut = dipole_rs.render_preview(scan.points, scan.normals, tmp_path / "cut.png", views=views, viewpoint=(0, 0, 0))
    whole = dipole_rs.render_preview(scan.points, scan.normals, tmp_path / "whole.png", views=views)
    cut_pixels, whole_pixels = _pixels(cut.path), _pixels(whole.path)
    for (name, box), (_, whole_box) in zip(cut.panels, whole.panels):
        assert box == whole_box
        inside, outside = _centre(cut_pixels, box, 0.6), _centre(whole_pixels, box, 0.6)
        drawn_inside, drawn_outside = ~np.all(inside > 0.97, axis=-1), ~np.all(outside > 0.97, axis=-1)
        assert _near(inside, FACING_AWAY)[drawn_inside].mean() < 0.05, name
        assert _near(outside, FACING_AWAY)[drawn_outside].mean() > 0.5, name
    for bad, message in (((0, 0), r"viewpoint must have shape \(3,\)"), ((0, np.nan, 0), "viewpoint: .*non-finite")):
        with pytest.raises(ValueError, match=message):
            dipole_rs.render_preview(scan.points, scan.normals, tmp_path / "x.png", viewpoint=bad)
    # The panorama: what the scanner saw, all round; facing it is lit, inside out is dark red.
    right = dipole_rs.render_preview(scan.points, scan.normals, tmp_path / "p.png", views=("panorama",),
                                     viewpoint=(0, 0, 0))
    wrong = dipole_rs.render_preview(scan.points, -scan.normals, tmp_path / "q.png", views=("panorama",),
                                     viewpoint=(0, 0, 0))
    (_, box), = right.panels
    (left, top, panel_right, bottom) = box
    assert (panel_right - left) > 1.5 * (bottom - top)  # 360 by at most 180 degrees
    lit, dark = _centre(_pixels(right.path), box, 0.8), _centre(_pixels(wrong.path), box, 0.8)
    drawn = ~np.all(lit > 0.97, axis=-1)
    assert drawn.mean() > 0.8  # the room fills it: every ray hit something
    assert _near(lit, FACING_AWAY)[drawn].mean() < 0.02
    assert _near(dark, FACING_AWAY)[~np.all(dark > 0.97, axis=-1)].mean() > 0.6
    with pytest.raises(ValueError, match="'panorama' view looks from the sensor: pass viewpoint="):
        dipole_rs.render_preview(scan.points, scan.normals, tmp_path / "x.png", views=("panorama",))


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"points": np.zeros((0, 3))}, ValueError, "at least one point"),
        ({"points": np.zeros((5, 2))}, ValueError, r"points must have shape \(n, 3\)"),
        ({"normals": np.zeros((4, 3))}, ValueError, "normals has 4 rows but points has 5"),
        ({"viewpoint": (0, 0)}, ValueError, r"viewpoint must have shape \(3,\)"),
        ({"viewpoint": np.zeros((4, 3))}, ValueError, "viewpoint has 4 rows but points has 5"),
        ({"viewpoint": (0, np.nan, 0)}, ValueError, "viewpoint: .*non-finite"),
        ({"up": "z"}, TypeError, "up"),
    ],
)
def test_sensor_views_bad_arguments(kwargs, error, message):
    from dipole_rs.preview import sensor_views

    arguments = {"points": np.eye(3)[[0, 1, 2, 0, 1]] + 2.0, **kwargs}
    with pytest.raises(error, match=message):
        sensor_views(arguments.pop("points"), arguments.pop("normals", None), **arguments)


def test_sensor_views_of_per_point_viewpoints():
    from dipole_rs.preview import sensor_views

    points = np.c_[np.random.default_rng(0).uniform(-1, 1, (100, 2)), np.zeros(100)]
    above = points + (0.0, 0.0, 5.0)  # each point seen from straight above it
    label, direction, _ = sensor_views(points, viewpoint=above)[0]
    assert label == "sensor" and direction == pytest.approx(np.array([0.0, 0.0, 1.0]))


def test_sensor_views_stand_a_frame_upright_whatever_its_axes():
    # A z-up frame seen horizontally (a floor facing +z, a wall facing the camera): screen up
    # is +z, where the floor faces; seen from above (an up hint) north is up, as on a map.
    from dipole_rs.preview import sensor_views

    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-3, 3, 400), rng.uniform(0, 5, 400), np.zeros(400)]
    wall = np.c_[rng.uniform(-3, 3, 300), np.full(300, 5.0), rng.uniform(0, 3, 300)]
    points = np.r_[floor, wall]
    normals = np.r_[np.tile([0.0, 0.0, 1.0], (400, 1)), np.tile([0.0, -1.0, 0.0], (300, 1))]
    label, direction, screen_up = sensor_views(points, normals, viewpoint=(0.0, -5.0, 1.5))[0]
    assert label == "sensor" and direction[1] < -0.9
    assert screen_up == pytest.approx(np.array([0.0, 0.0, 1.0]), abs=0.2)
    # the same frame in camera coordinates (y down, z forward): screen up is -y
    camera = points[:, [0, 2, 1]] * (1.0, -1.0, 1.0)
    camera_normals = normals[:, [0, 2, 1]] * (1.0, -1.0, 1.0)
    _, _, screen_up = sensor_views(camera, camera_normals, viewpoint=(0.0, -1.5, -5.0))[0]
    assert screen_up == pytest.approx(np.array([0.0, -1.0, 0.0]), abs=0.2)
    # from above: north up, whatever the normals
    _, _, screen_up = sensor_views(floor, -np.tile([0.3, 0.3, -1.0], (400, 1)), up=(0, 0, 1))[0]
    assert screen_up == pytest.approx(np.array([0.0, 1.0, 0.0]))


def test_an_isolated_point_does_not_cover_the_picture(tmp_path, monkeypatch):
    # A stray return far off a plane's corner, marked low-confidence: its splat is as wide as a
    # few typical spacings, not as its gap to the plane.
    import dipole_rs.preview as preview

    side = np.linspace(-1, 1, 200)
    plane = np.c_[np.repeat(side, 200), np.tile(side, 200), np.zeros(40_000)]
    points = np.r_[plane, [[1.4, 1.4, 0.0]]]
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    confidence = np.r_[np.ones(40_000), 0.0]

    def marked(name):
        info = dipole_rs.render_preview(points, normals, tmp_path / name, confidence=confidence, views=("front",))
        (_, (left, top, right, bottom)), = info.panels
        return _near(_pixels(info.path)[top:bottom, left:right], LOW_CONFIDENCE).mean()

    capped = marked("capped.png")
    monkeypatch.setattr(preview, "SPLAT_SPACING_CAP", np.inf)
    assert 0 < capped < 0.3 * marked("uncapped.png")


def test_sensor_views_of_stations_inside():
    # A room seen from inside by two stations (one viewpoint per point): no one position for a
    # panorama or a cut, so the default views; one station given per point is one viewpoint.
    from dipole_rs.preview import DEFAULT_VIEWS, SURROUNDED_VIEWS, sensor_views

    points, _ = fibonacci_sphere(2000)
    stations = np.where((points[:, 0] > 0)[:, None], [0.2, 0.0, 0.0], [-0.2, 0.0, 0.0])
    assert sensor_views(points, viewpoint=stations) == list(DEFAULT_VIEWS)
    assert sensor_views(points, viewpoint=np.zeros((2000, 3))) == list(SURROUNDED_VIEWS)


@pytest.mark.parametrize("scale", [1e200, 1e-200])
def test_the_picture_does_not_depend_on_the_scale(tmp_path, sphere, scale):
    import warnings

    points, normals = sphere
    views = ("panorama", "front", "oblique")
    unit = dipole_rs.render_preview(points, normals, tmp_path / "unit.png", views=views, viewpoint=(0, 0, 0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow, no underflow
        scaled = dipole_rs.render_preview(points * scale, normals, tmp_path / "scaled.png", views=views,
                                          viewpoint=(0, 0, 0))
    assert np.abs(_pixels(unit.path) - _pixels(scaled.path)).mean() < 0.002
    # nothing left to draw in a panel (every point at the viewpoint) is an empty panel, not an error
    dipole_rs.render_preview(np.zeros((5, 3)), normals[:5], tmp_path / "empty.png", views=("panorama",),
                             viewpoint=(0, 0, 0))
