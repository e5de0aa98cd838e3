"""Tests of reading PTX (Leica Cyclone's terrestrial scans) and of orienting a PTX scan."""

from __future__ import annotations

import numpy as np
import pytest

from dipole_rs import captures, cli
from dipole_rs.io import PointCloudFormatError, detect_format, read_point_cloud, write_point_cloud


def rotation_z(degrees):
    t = np.radians(degrees)
    return np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])


def ptx_scan(local, filled, columns, rows, matrix, *, colours=None, position=None, transposed=False):
    """One scan's PTX text built by hand: `local` (columns * rows, 3) in grid order (column by
    column), `filled` which cells have a return (the others are written 0 0 0), `matrix` (4, 4)
    in the row-vector convention (written transposed with ``transposed=True``)."""
    position = matrix[3, :3] if position is None else position
    written = matrix.T if transposed else matrix
    lines = [str(columns), str(rows), " ".join(f"{v:.17g}" for v in position)]
    lines += [" ".join(f"{v:.17g}" for v in axis) for axis in matrix[:3, :3]]
    lines += [" ".join(f"{v:.17g}" for v in row) for row in written]
    for i in range(columns * rows):
        xyz = local[i] if filled[i] else (0.0, 0.0, 0.0)
        values = [f"{v:.17g}" for v in xyz] + [f"{0.25 + i / (4 * columns * rows):.6f}" if filled[i] else "0.5"]
        if colours is not None:
            values += [str(c) for c in colours[i]]
        lines.append(" ".join(values))
    return "\n".join(lines) + "\n"


def affine(rotation, translation):
    matrix = np.eye(4)
    matrix[:3, :3], matrix[3, :3] = rotation, translation
    return matrix


def two_scans(tmp_path, transposed=False):
    rng = np.random.default_rng(0)
    first = rng.normal(size=(12, 3)) + 3
    filled_first = np.ones(12, bool)
    filled_first[[2, 7]] = False
    second = rng.normal(size=(6, 3)) + 3
    filled_second = np.ones(6, bool)
    m1 = affine(rotation_z(90).T, (10.0, 20.0, 1.5))
    m2 = affine(np.eye(3), (-4.0, 0.0, 2.0))
    text = ptx_scan(first, filled_first, 3, 4, m1, transposed=transposed)
    text += ptx_scan(second, filled_second, 2, 3, m2, transposed=transposed)
    path = tmp_path / "site.ptx"
    path.write_text(text)
    return path, (first, filled_first, m1), (second, filled_second, m2)


@pytest.mark.parametrize("transposed", [False, True])
def test_every_scan_transformed_with_its_scanner_as_viewpoint(tmp_path, transposed):
    path, (first, filled_first, m1), (second, filled_second, m2) = two_scans(tmp_path, transposed)
    cloud = read_point_cloud(path)
    assert cloud.format == "ptx" and len(cloud) == 10 + 6
    expected = np.vstack([first[filled_first] @ m1[:3, :3] + m1[3, :3], second @ m2[:3, :3] + m2[3, :3]])
    np.testing.assert_allclose(cloud.points, expected, atol=1e-12)
    # rotated 90 degrees about z: local +x is global +y
    np.testing.assert_allclose(cloud.points[0] - m1[3, :3], [-first[0, 1], first[0, 0], first[0, 2]], atol=1e-12)
    assert cloud.viewpoint is None
    np.testing.assert_array_equal(cloud.viewpoints[:10], np.tile([10, 20, 1.5], (10, 1)))
    np.testing.assert_array_equal(cloud.viewpoints[10:], np.tile([-4, 0, 2], (6, 1)))
    np.testing.assert_array_equal(cloud.properties["scan_index"], [0] * 10 + [1] * 6)
    cells = np.flatnonzero(filled_first)
    np.testing.assert_array_equal(cloud.properties["row"][:10], cells % 4)  # 4 rows, column by column
    np.testing.assert_array_equal(cloud.properties["column"][:10], cells // 4)
    assert cloud.properties["intensity"].dtype == np.float32
    np.testing.assert_allclose(cloud.properties["intensity"][:2], [0.25, 0.25 + 1 / 48], atol=1e-6)
    assert "red" not in cloud.properties
    scans = cloud.meta["ptx"]["scans"]
    assert [(s["columns"], s["rows"], s["points"]) for s in scans] == [(3, 4, 10), (2, 3, 6)]


def test_one_scan_with_colour_and_a_sniffed_name(tmp_path):
    rng = np.random.default_rng(1)
    local = rng.normal(size=(6, 3)) + 2
    colours = rng.integers(0, 256, (6, 3))
    path = tmp_path / "scan.txt"  # a text name: the header tells it is PTX
    path.write_text(ptx_scan(local, np.ones(6, bool), 2, 3, np.eye(4), colours=colours))
    assert detect_format(path) == "ptx"
    cloud = read_point_cloud(path)
    np.testing.assert_array_equal(cloud.viewpoint, [0, 0, 0])
    assert cloud.viewpoints is None and "scan_index" not in cloud.properties
    for k, name in enumerate(("red", "green", "blue")):
        assert cloud.properties[name].dtype == np.uint8
        np.testing.assert_array_equal(cloud.properties[name], colours[:, k])
    floats = tmp_path / "floats.ptx"  # colour as 0-1 floats, as some exporters write it
    floats.write_text(ptx_scan(local, np.ones(6, bool), 2, 3, np.eye(4), colours=np.round(colours / 255, 4)))
    np.testing.assert_array_equal(read_point_cloud(floats).properties["red"], colours[:, 0])


def test_crlf_lines_and_a_trailing_blank_line(tmp_path):
    local = np.random.default_rng(2).normal(size=(4, 3)) + 2
    text = ptx_scan(local, np.ones(4, bool), 2, 2, np.eye(4))
    path = tmp_path / "dos.ptx"
    path.write_bytes((text + "\n").replace("\n", "\r\n").encode())
    np.testing.assert_allclose(read_point_cloud(path).points, local, atol=1e-12)


@pytest.mark.parametrize("mutate, message, line", [
    (lambda lines: lines[:13], "4 point lines expected, the file ends after 3", 13),
    (lambda lines: ["x"] + lines[1:], "positive number of columns or rows", 1),
    (lambda lines: lines[:3] + ["1 0"] + lines[4:], "4 lines of 3 numbers", 1),
    (lambda lines: lines[:9] + ["1 2 3 2"] + lines[10:], "not affine", 7),
    (lambda lines: lines[:11] + ["1 2 3"] + lines[12:], "expected 4 values on every point line", 12),
    (lambda lines: lines[:12] + ["1 2 three 0.5"] + lines[13:], "not a number", 13),
])
def test_malformed_files_name_the_line(tmp_path, mutate, message, line):
    local = np.random.default_rng(3).normal(size=(4, 3)) + 2
    lines = ptx_scan(local, np.ones(4, bool), 2, 2, np.eye(4)).splitlines()
    path = tmp_path / "bad.ptx"
    path.write_text("\n".join(mutate(lines)) + "\n")
    with pytest.raises(PointCloudFormatError, match=message) as error:
        read_point_cloud(path)
    assert error.value.line == line


def test_ptx_is_read_only(tmp_path):
    target = tmp_path / "out.ptx"
    with pytest.raises(ValueError, match="PTX is read only"):
        write_point_cloud(target, np.zeros((3, 3)), None)
    assert not target.exists()


def test_a_multi_scan_ptx_is_written_as_e57_one_scan_per_position(tmp_path):
    path, _, _ = two_scans(tmp_path)
    cloud = read_point_cloud(path)
    target = tmp_path / "site.e57"
    write_point_cloud(target, cloud.points, np.tile([0.0, 0.0, 1.0], (len(cloud), 1)), cloud.properties, like=cloud)
    back = read_point_cloud(target)
    np.testing.assert_allclose(back.points, cloud.points, atol=1e-12)
    np.testing.assert_array_equal(back.viewpoints, cloud.viewpoints)
    np.testing.assert_array_equal(back.properties["row"], cloud.properties["row"])
    assert len(back.meta["e57"]["scans"]) == 2


@pytest.fixture(scope="module")
def room_ptx(tmp_path_factory):
    """A room scanned from inside, written as a PTX scan in the scanner's coordinates with a
    registration (a turn about z and a shift), and the true normals in the global frame."""
    scene = captures.room_scene(seed=1)
    station = np.array([2.0, 1.5, 1.4])
    scan = captures.terrestrial_scan(scene, station, step_deg=1.0)
    rows, columns = int(scan.pixel[:, 0].max()) + 1, 360
    local = np.zeros((columns * rows, 3))
    cell = scan.pixel[:, 1] * rows + scan.pixel[:, 0]  # column by column
    local[cell] = scan.points
    filled = np.zeros(columns * rows, bool)
    filled[cell] = True
    matrix = affine(rotation_z(30).T, (100.0, 200.0, 10.0))
    path = tmp_path_factory.mktemp("ptx") / "room.ptx"
    path.write_text(ptx_scan(local, filled, columns, rows, matrix))
    order = np.argsort(cell)  # the file's order
    return path, scan.normals[order] @ matrix[:3, :3], matrix[3, :3]


def facing(cloud, truth, viewpoint):
    rays = viewpoint - cloud.points
    agree = np.einsum("ij,ij->i", cloud.normals, truth) > 0
    seen = np.abs(np.einsum("ij,ij->i", truth, rays / np.linalg.norm(rays, axis=1, keepdims=True))) > 0.35
    return float(agree[seen].mean())


def test_the_cli_orients_a_ptx_scan_towards_its_scanner(room_ptx, tmp_path, capsys):
    path, truth, scanner = room_ptx
    out = tmp_path / "room.oriented.ply"
    assert cli.main([str(path), "--no-network", "-o", str(out)]) == 0
    assert "viewpoint (100, 200, 10) from the file's scan origin" in capsys.readouterr().err
    assert facing(read_point_cloud(out), truth, scanner) >= 0.99
    # Without the file's scanner position the closed room comes out inside out.
    assert cli.main([str(path), "--no-network", "--no-hints", "-o", str(out), "-q"]) == 0
    assert facing(read_point_cloud(out), truth, scanner) <= 0.05
    # The default output is PLY beside it (PTX cannot hold normals); .ptx is refused up front.
    assert cli.main([str(path), "--no-network", "-q"]) == 0
    assert read_point_cloud(path.with_name("room.oriented.ply")).format.startswith("ply")
    assert cli.main([str(path), "-o", str(tmp_path / "x.ptx")]) == 2
    assert "read only" in capsys.readouterr().err and not (tmp_path / "x.ptx").exists()


def test_tiles_of_ptx_cannot_be_written_back_as_ptx(tmp_path, capsys):
    pytest.importorskip("dask.distributed")
    from dipole_rs import distributed

    path, _, _ = two_scans(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(ValueError, match="site.ptx is PTX, which is read only"):
        distributed.orient_tiled([path], out_dir=out)
    assert cli.main([str(path), "--out-dir", str(out)]) == 2
    err = capsys.readouterr().err
    assert "read only" in err and "pass --out-format" in err and not any(out.iterdir())


def test_ptx_tiles_are_written_in_the_out_format(tmp_path, capsys):
    pytest.importorskip("dask.distributed")
    import json

    path, _, _ = two_scans(tmp_path)
    big = tmp_path / "stations"
    big.mkdir()
    # Two stations of the room as two PTX files, oriented as tiles of one cloud, written as E57.
    scene = captures.room_scene(seed=2)
    for name, station in (("a.ptx", (-1.5, -1.0, 1.4)), ("b.ptx", (1.8, 1.2, 1.2))):
        scan = captures.terrestrial_scan(scene, np.array(station), step_deg=2.0)
        rows = int(scan.pixel[:, 0].max()) + 1
        local = np.zeros((180 * rows, 3))
        cell = scan.pixel[:, 1] * rows + scan.pixel[:, 0]
        local[cell] = scan.points
        filled = np.zeros(len(local), bool)
        filled[cell] = True
        (big / name).write_text(ptx_scan(local, filled, 180, rows, affine(np.eye(3), station)))
    out = tmp_path / "oriented"
    out.mkdir()
    report = tmp_path / "report.json"
    assert cli.main([str(big / "a.ptx"), str(big / "b.ptx"), "--out-dir", str(out), "--dask", "--no-network",
                     "--out-format", "e57", "--json", str(report), "-q"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["a.e57", "b.e57"]
    assert json.loads(report.read_text())["output"]["out_format"] == "e57"
    for name in ("a", "b"):
        source, written = read_point_cloud(big / f"{name}.ptx"), read_point_cloud(out / f"{name}.e57")
        np.testing.assert_allclose(written.points, source.points, atol=1e-9)
        np.testing.assert_array_equal(written.viewpoint, source.viewpoint)
        rays = source.viewpoint - written.points
        assert np.mean(np.einsum("ij,ij->i", written.normals, rays) > 0) >= 0.98
    assert cli.main([str(path), "--out-dir", str(out), "--out-format", "ptx"]) == 2
    assert "--out-format: out_format must be one of" in capsys.readouterr().err
    assert cli.main([str(path), "--out-format", "e57"]) == 2
    assert "--out-format is for --out-dir" in capsys.readouterr().err


def test_cloudcompare_reads_the_same_coordinates(tmp_path):
    # An independent reader of the format (its PTX filter) agrees on the matrix's convention.
    import os
    import shutil
    import subprocess

    if shutil.which("CloudCompare") is None:
        pytest.skip("CloudCompare is not installed (Debian package cloudcompare)")
    path, (first, filled, m1), _ = two_scans(tmp_path)
    one = tmp_path / "one.ptx"
    one.write_text("\n".join(path.read_text().splitlines()[:10 + 12]) + "\n")  # the first scan
    subprocess.run(["CloudCompare", "-SILENT", "-O", str(one), "-C_EXPORT_FMT", "ASC", "-SAVE_CLOUDS"],
                   cwd=tmp_path, env={**os.environ, "QT_QPA_PLATFORM": "offscreen"}, check=True, timeout=120,
                   capture_output=True)
    (saved,) = tmp_path.glob("one_*.asc")
    theirs = np.loadtxt(saved)[:, :3]
    np.testing.assert_allclose(theirs, read_point_cloud(one).points, atol=1e-5)  # theirs is float32


def test_a_subset_of_a_ptx_cloud_counts_its_scans_again(tmp_path):
    path, _, _ = two_scans(tmp_path)
    cloud = read_point_cloud(path)
    picked = cloud.select(np.arange(len(cloud)) % 2 == 0)
    assert [s["points"] for s in picked.meta["ptx"]["scans"]] == [5, 3]
    np.testing.assert_array_equal(picked.viewpoints, cloud.viewpoints[::2])


def test_e57_from_ptx_keeps_each_scans_registration_as_its_pose(tmp_path):
    import pye57

    path, (first, filled, m1), _ = two_scans(tmp_path)
    cloud = read_point_cloud(path)
    target = tmp_path / "posed.e57"
    write_point_cloud(target, cloud.points, None, cloud.properties, like=cloud)
    back = read_point_cloud(target)
    np.testing.assert_allclose(back.points, cloud.points, atol=1e-9)
    np.testing.assert_array_equal(back.viewpoints, cloud.viewpoints)
    e57 = pye57.E57(str(target))
    header = e57.get_header(0)
    raw = e57.read_scan_raw(0, ignore_unsupported_fields=True)
    rotation = header.rotation_matrix
    e57.close()
    # The first scan (turned 90 degrees about z) is stored in its scanner's own frame, as in the PTX.
    np.testing.assert_allclose(rotation, m1[:3, :3].T, atol=1e-12)
    np.testing.assert_allclose(np.c_[raw["cartesianX"], raw["cartesianY"], raw["cartesianZ"]], first[filled],
                               atol=1e-9)


def test_quaternions_of_rotations_round_trip():
    from dipole_rs.io.e57 import _quaternion, _rotation_matrix

    rng = np.random.default_rng(7)
    rotations = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for _ in range(50):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        rotations.append(q * np.sign(np.linalg.det(q)))
    for rotation in rotations:
        q = _quaternion(rotation)
        assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
        np.testing.assert_allclose(_rotation_matrix(q), rotation, atol=1e-12)
    assert _quaternion(np.diag([1.0, 1.0, -1.0])) is None  # a reflection
    assert _quaternion(2 * np.eye(3)) is None  # scaled


def test_the_confident_points_of_a_ptx_written_as_e57_keep_their_scans_pose(tmp_path, monkeypatch):
    import dipole_rs

    path, _, (second, _, m2) = two_scans(tmp_path)
    cloud = read_point_cloud(path)

    def orient_detailed(points, normals=None, **kwargs):  # sure of the second scan only
        confidence = (cloud.properties["scan_index"] == 1).astype(np.float32)
        return dipole_rs.Orientation(np.tile(np.float32([0, 0, 1]), (len(points), 1)), confidence, k=20)

    monkeypatch.setattr(dipole_rs, "orient_detailed", orient_detailed)
    out = tmp_path / "sure.e57"
    assert cli.main([str(path), "-o", str(out), "--min-confidence", "0.5", "-q"]) == 0
    back = read_point_cloud(out)
    np.testing.assert_allclose(back.points, second @ m2[:3, :3] + m2[3, :3], atol=1e-9)
    np.testing.assert_array_equal(back.viewpoint, [-4, 0, 2])  # one scan left, at its scanner


def test_the_panorama_of_a_y_up_scan_is_drawn_upright(room_ptx, tmp_path):
    # The room's PTX registered with z up, and the same scan registered into a y-up frame: the
    # scanner's axes come with the file, so both panoramas are the same picture.
    pytest.importorskip("matplotlib")
    import matplotlib.image

    path, _, _ = room_ptx
    lines = path.read_text().splitlines()
    z_to_y = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # row-vector: z -> +y, y -> -z
    matrix = np.array([[float(v) for v in line.split()] for line in lines[6:10]])
    matrix[:3, :3] = matrix[:3, :3] @ z_to_y
    matrix[3, :3] = matrix[3, :3] @ z_to_y
    y_up = tmp_path / "room-y-up.ptx"
    y_up.write_text("\n".join(lines[:2] + [" ".join(f"{v:.17g}" for v in matrix[3, :3])]
                              + [" ".join(f"{v:.17g}" for v in row) for row in matrix[:3, :3]]
                              + [" ".join(f"{v:.17g}" for v in row) for row in matrix] + lines[10:]) + "\n")
    pictures = []
    for source in (path, y_up):
        png = tmp_path / f"{source.stem}.png"
        assert cli.main([str(source), "--no-network", "-o", str(tmp_path / f"{source.stem}.ply"), "--preview",
                         str(png), "-q"]) == 0
        pictures.append(matplotlib.image.imread(png)[..., :3])
    # The same picture in every panel (the panorama, from above, from below, from the side): the
    # same pixels drawn, and the same ones drawn in the facing-away red (the hues of the facing
    # points follow the normals' directions in each file's frame, so they differ).
    def drawn(picture):
        return np.any(picture < 0.97, axis=2)

    def away(picture):
        return (picture[..., 0] > picture[..., 2] + 0.15) & (picture[..., 1] < 0.35)

    a, b = pictures
    assert drawn(a).mean() > 0.2
    assert np.mean(drawn(a) != drawn(b)) < 0.01
    assert np.mean(away(a) != away(b)) < 0.01
    from dipole_rs.cli import _scanner_vertical

    np.testing.assert_allclose(_scanner_vertical(read_point_cloud(y_up)), [0, 1, 0], atol=1e-12)
