"""dipole_rs.distributed: tiled orientation on Dask (an in-process cluster, small clouds)."""

import sys

import numpy as np
import pytest

pytest.importorskip("dask.distributed")
laspy = pytest.importorskip("laspy")

import dipole_rs  # noqa: E402
from dipole_rs import distributed as D  # noqa: E402
from dipole_rs.io import read_point_cloud  # noqa: E402

OPTIONS = {"network": False}  # the network-free rule: the same on both paths, twice as fast


@pytest.fixture(scope="module")
def client():
    from dask.distributed import Client

    with Client(processes=False, n_workers=2, threads_per_worker=1, dashboard_address=":0") as c:
        yield c


def bumpy_sphere(n, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = 1 + 0.05 * np.sin(5 * d[:, 0]) * np.sin(5 * d[:, 1])
    return d * r[:, None], d  # the radial direction is outward on this mild bump


def terrain(n, size=2.0, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, size, size=(n, 2))
    z = 0.1 * np.sin(5 * xy[:, 0]) * np.cos(3.5 * xy[:, 1])
    gx = 0.5 * np.cos(5 * xy[:, 0]) * np.cos(3.5 * xy[:, 1])
    gy = -0.35 * np.sin(5 * xy[:, 0]) * np.sin(3.5 * xy[:, 1])
    up = np.c_[-gx, -gy, np.ones(n)]
    return np.c_[xy, z], up / np.linalg.norm(up, axis=1, keepdims=True)


def agreement(a, b):
    return float(np.mean(np.einsum("ij,ij->i", a, b) > 0))


def write_las(path, points):
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = [1e-5] * 3
    header.offsets = [0.0, 0.0, 0.0]
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = np.arange(len(points)) % 65535
    las.write(str(path))


@pytest.mark.parametrize("shape", ["closed", "terrain"])
def test_tiled_agrees_with_single_machine(client, shape):
    points, truth = bumpy_sphere(80_000) if shape == "closed" else terrain(80_000)
    single = dipole_rs.orient(points, **OPTIONS)
    seen = []
    tiled, report = D.orient_tiled(points, tile_size=20_000, client=client, progress=seen.append,
                                   return_report=True, **OPTIONS)
    assert tiled.shape == points.shape and tiled.dtype == np.float32
    assert np.allclose(np.linalg.norm(tiled, axis=1), 1, atol=1e-4)
    assert 4 <= report["tiles"] <= 9
    assert sum(report["core_points"]) == len(points)
    assert min(report["halo_points"]) > 0
    assert agreement(tiled, single) >= 0.999
    assert agreement(tiled, truth) >= agreement(single, truth) - 0.001
    assert seen[-1].done == seen[-1].total == report["tiles"]
    assert seen[-1].points_done == len(points) and seen[-1].points_per_second > 0
    assert "tiles" in seen[-1].line()


def test_the_report_counts_copies_and_far_points(client):
    points, truth = terrain(20_000)
    copies = np.random.default_rng(1).integers(0, len(points), 500)
    junk = np.array([[-2000.0, 5000.0, 30.0], [3000.0, -4000.0, 0.0]])
    cloud = np.vstack([points, points[copies], junk])
    normals, report = D.orient_tiled(cloud, tile_size=10_000, client=client, return_report=True, **OPTIONS)
    assert report["duplicate_points"] == 500 and report["far_points"] == 2
    assert agreement(normals[:len(points)], truth) >= 0.999
    assert np.array_equal(normals[len(points):len(points) + 500], normals[copies])  # each as its original
    plain = D.orient_tiled(points, tile_size=10_000, client=client, return_report=True, **OPTIONS)[1]
    assert plain["duplicate_points"] == 0 and plain["far_points"] == 0


def _flipping(monkeypatch, which):
    """Make `_orient_tile` return tile `which` (a predicate on the Tile) with its sign flipped,
    as a tile oriented the wrong way round would come back."""
    original = D._orient_tile

    def flipped(tile, *args, **kwargs):
        summary, payload = original(tile, *args, **kwargs)
        if which(tile):
            payload = dict(payload, normals=-payload["normals"])
            records = dict(summary["records"], normals=-summary["records"]["normals"])
            centroids, moments = summary["moments"]
            summary = dict(summary, records=records, moments=(centroids, -moments),
                           reference_agreement=-summary["reference_agreement"])
        return summary, payload

    monkeypatch.setattr(D, "_orient_tile", flipped)


def test_flipped_tile_is_fixed_by_the_halos(client, monkeypatch):
    points, truth = bumpy_sphere(80_000, seed=1)
    _flipping(monkeypatch, lambda tile: tile.index == 1)
    tiled, report = D.orient_tiled(points, tile_size=20_000, client=client, return_report=True, **OPTIONS)
    assert report["signs"][1] == -1 and report["signs"].count(-1) == 1
    assert agreement(tiled, truth) >= 0.999


def _terrain_tiles(tmp_path, n=60_000):
    """Three adjacent LAS tiles and an island tile that touches none of them (a gap of 0.3,
    far more than the halo)."""
    points, truth = terrain(n, size=2.0, seed=2)
    boxes = {"a": (0, 1, 0, 1), "b": (1, 2, 0, 1), "c": (0, 1, 1, 2), "island": (1.3, 2, 1.3, 2)}
    folder = tmp_path / "tiles"
    folder.mkdir()
    files, truths = [], []
    for name, (x0, x1, y0, y1) in boxes.items():
        inside = (points[:, 0] >= x0) & (points[:, 0] < x1) & (points[:, 1] >= y0) & (points[:, 1] < y1)
        write_las(folder / f"{name}.las", points[inside])
        files.append(folder / f"{name}.las")
        truths.append(truth[inside])
    return folder, files, truths


def test_las_tiles_round_trip_and_isolated_tile_takes_the_field(client, tmp_path, monkeypatch):
    folder, files, truths = _terrain_tiles(tmp_path)
    island = files.index(folder / "island.las")
    _flipping(monkeypatch, lambda tile: tile.part == island)
    out = tmp_path / "out"
    out.mkdir()
    # No hint (the terrain's implied up would sign every group by the global sample instead).
    result, report = D.orient_tiled(folder, client=client, out_dir=out, confidence=True, return_report=True,
                                    implied_hints=False, **OPTIONS)
    assert result is None
    assert report["tiles"] == 4
    groups = {tuple(g["tiles"]): g for g in report["groups"]}
    assert groups[(island,)]["rule"] == "field" and groups[(island,)]["flipped"]
    for path, truth in zip(files, truths):
        original = read_point_cloud(path)
        written = read_point_cloud(out / path.name)
        assert written.format == "las"
        np.testing.assert_array_equal(written.points, original.points)
        np.testing.assert_array_equal(written.properties["intensity"], original.properties["intensity"])
        assert written.normals is not None
        assert agreement(written.normals, truth) >= 0.999
        conf = written.properties["orientation_confidence"]
        assert conf.shape == (len(truth),) and np.all((conf >= 0) & (conf <= 1))
    assert not any(p.name.startswith(".") or "tmp" in p.name for p in out.iterdir())


def test_a_hinted_cloud_signs_its_groups_by_the_global_sample(client, tmp_path, monkeypatch):
    # The terrain's global sample implies up: the island, come back flipped, is signed by its
    # agreement with the sample near it.
    _, files, truths = _terrain_tiles(tmp_path, n=30_000)
    island = [f.name for f in files].index("island.las")
    _flipping(monkeypatch, lambda tile: tile.part == island)
    normals, report = D.orient_tiled([str(f) for f in files], client=client, return_report=True, **OPTIONS)
    assert report["sample"]["stats"]["implied_hint"] == {"up": [0.0, 0.0, 1.0]}
    assert {g["rule"] for g in report["groups"]} == {"sample"}
    assert [g["flipped"] for g in report["groups"] if g["tiles"] == [island]] == [True]
    for got, truth in zip(normals, truths):
        assert agreement(got, truth) >= 0.999


def test_file_source_without_out_dir_returns_per_file_normals(client, tmp_path):
    _, files, truths = _terrain_tiles(tmp_path, n=30_000)
    normals = D.orient_tiled([str(f) for f in files], client=client, **OPTIONS)
    assert [len(x) for x in normals] == [len(t) for t in truths]
    for got, truth in zip(normals, truths):
        assert agreement(got, truth) >= 0.999


def test_big_file_is_split_into_tiles(client, tmp_path):
    points, truth = terrain(40_000, seed=3)
    write_las(tmp_path / "one.las", points)
    normals, report = D.orient_tiled([tmp_path / "one.las"], tile_size=10_000, client=client, return_report=True,
                                     **OPTIONS)
    assert report["tiles"] >= 4 and sum(report["core_points"]) == len(points)
    assert agreement(normals[0], truth) >= 0.999


def _cli_tiles(tmp_path, *flags):
    """The CLI on four terrain tiles with --out-dir, --dask, --no-network, --json and `flags`:
    ``(files, truths, out_dir, report)``."""
    import json

    from dipole_rs.cli import main

    _, files, truths = _terrain_tiles(tmp_path, n=20_000)
    out = tmp_path / "oriented"
    out.mkdir()
    report_path = tmp_path / "report.json"
    assert main([str(f) for f in files] + ["--out-dir", str(out), "--dask", "--no-network", "--json",
                                           str(report_path), *flags]) == 0
    return files, truths, out, json.loads(report_path.read_text())


def test_cli_tiles_to_out_dir(tmp_path, capsys):
    from dipole_rs.cli import main

    files, truths, out, report = _cli_tiles(tmp_path)
    err = capsys.readouterr().err
    assert "4/4 tiles" in err and "points/s" in err and "up (0, 0, 1)" in err
    for path, truth in zip(files, truths):
        assert agreement(read_point_cloud(out / path.name).normals, truth) >= 0.999
    assert report["version"] == dipole_rs.__version__ and report["model_version"]
    assert report["inputs"] == [str(f) for f in files]
    assert report["output"] == {"out_dir": str(out), "confidence_property": None, "min_confidence": None,
                                "points": sum(len(t) for t in truths), "out_format": None}
    assert report["hints"] == {"up": [0.0, 0.0, 1.0]} and report["options"]["network"] is False
    tiled = report["tiled"]
    total = sum(len(t) for t in truths)
    assert tiled["points"] == total and tiled["tiles"] == 4 and sum(tiled["core_points"]) == total
    assert len(tiled["signs"]) == 4 and {g["rule"] for g in tiled["groups"]} == {"sample"}
    assert tiled["timings"]["total"] > 0
    assert main([str(files[0]), "--out-dir", str(out), "--json", str(tmp_path / "missing" / "r.json")]) == 2
    assert "--json directory does not exist" in capsys.readouterr().err


def test_min_confidence_leaves_the_doubtful_points_out_of_the_files(client, tmp_path):
    # A noisy closed surface in two LAS files (a terrain's points, with its implied up, are all certain).
    points, _ = bumpy_sphere(30_000, seed=5)
    points += np.random.default_rng(5).normal(scale=0.01, size=points.shape)
    files = [tmp_path / "west.las", tmp_path / "east.las"]
    for path, half in zip(files, (points[:, 0] < 0, points[:, 0] >= 0)):
        write_las(path, points[half])
    everything, sure = tmp_path / "all", tmp_path / "sure"
    everything.mkdir()
    sure.mkdir()
    common = dict(client=client, confidence=True, return_report=True, **OPTIONS)
    _, full_report = D.orient_tiled(files, out_dir=everything, **common)
    # A threshold that leaves out half the points that are not certain.
    confidences = [read_point_cloud(everything / f.name).properties["orientation_confidence"] for f in files]
    pooled = np.concatenate(confidences)
    threshold = float(np.median(pooled[pooled < 1]))
    _, report = D.orient_tiled(files, out_dir=sure, min_confidence=threshold, **common)
    assert full_report["points_written"] == report["points"] == len(points)
    assert report["min_confidence"] == threshold
    assert report["points_written"] == sum(int((c >= threshold).sum()) for c in confidences) < report["points"]
    for path, confidence in zip(files, confidences):
        full, kept = read_point_cloud(everything / path.name), read_point_cloud(sure / path.name)
        chosen = confidence >= threshold
        assert kept.format == "las" and len(kept) == chosen.sum()
        np.testing.assert_array_equal(kept.points, full.points[chosen])
        np.testing.assert_array_equal(kept.normals, full.normals[chosen])
        np.testing.assert_array_equal(kept.properties["intensity"], full.properties["intensity"][chosen])
        assert kept.properties["orientation_confidence"].min() >= threshold
    with pytest.raises(ValueError, match="min_confidence is for files written to out_dir"):
        D.orient_tiled(files, client=client, min_confidence=0.5, **OPTIONS)
    with pytest.raises(ValueError, match=r"min_confidence must be in \[0, 1\]"):
        D.orient_tiled(files, client=client, out_dir=sure, min_confidence=2.0, **OPTIONS)
    with pytest.raises(TypeError, match="min_confidence must be a number"):
        D.orient_tiled(files, client=client, out_dir=sure, min_confidence="high", **OPTIONS)


def test_cli_tiles_with_min_confidence(tmp_path, capsys):
    from dipole_rs.cli import main

    files, truths, out, report = _cli_tiles(tmp_path, "--min-confidence", "0.99")
    written = sum(len(read_point_cloud(out / f.name)) for f in files)
    total = sum(len(t) for t in truths)
    assert report["output"]["min_confidence"] == 0.99 and report["output"]["points"] == written <= total
    assert f"{written} points of {total} ({total - written} below confidence 0.99 left out)" in capsys.readouterr().err
    assert main([str(files[0]), "--out-dir", str(out), "--min-confidence", "7"]) == 2
    assert "--min-confidence must be in 0-1" in capsys.readouterr().err


def test_cli_several_inputs_need_out_dir(tmp_path, capsys):
    from dipole_rs.cli import main

    _, files, _ = _terrain_tiles(tmp_path, n=4_000)
    assert main([str(f) for f in files]) == 2
    assert "--out-dir" in capsys.readouterr().err
    assert main([str(files[0]), "--out-dir", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main([str(files[0]), "--out-dir", str(tmp_path), "--mesh", "m.ply"]) == 2
    assert "--mesh" in capsys.readouterr().err
    assert main([str(files[0]), "--out-dir", str(tmp_path), "--preview", str(tmp_path / "p.jpg")]) == 2
    assert "--preview" in capsys.readouterr().err
    text = tmp_path / "tile.xyz"  # its output, text too, could not hold the confidence
    text.write_text("0 0 0\n1 0 0\n0 1 0\n")
    out = tmp_path / "out"
    out.mkdir()
    assert main([str(files[0]), str(text), "--out-dir", str(out), "--confidence"]) == 2
    assert "--confidence" in capsys.readouterr().err and not any(out.iterdir())


def test_bad_inputs(client, tmp_path):
    points, _ = terrain(5_000)
    with pytest.raises(ValueError, match="empty list"):
        D.orient_tiled([], client=client)
    with pytest.raises(FileNotFoundError, match="no such file"):
        D.orient_tiled([tmp_path / "nope.las"], client=client)
    with pytest.raises(ValueError, match="no files"):
        D.orient_tiled(tmp_path, client=client)
    with pytest.raises(ValueError, match="out_dir is for file sources"):
        D.orient_tiled(points, client=client, out_dir=tmp_path)
    with pytest.raises(ValueError, match="points"):
        D.orient_tiled(points[:, :2], client=client)
    with pytest.raises(TypeError, match="known"):
        D.orient_tiled(points, client=client, known=np.ones(len(points), bool))
    with pytest.raises(ValueError, match="tile_size"):
        D.orient_tiled(points, client=client, tile_size=10)
    with pytest.raises(ValueError, match="halo"):
        D.orient_tiled(points, client=client, halo=0)
    with pytest.raises(TypeError, match="client"):
        D.orient_tiled(points, client=42)
    with pytest.raises(TypeError, match="progress"):
        D.orient_tiled(points, client=client, progress="yes")
    with pytest.raises(ValueError, match="one viewpoint"):
        D.orient_tiled(points, client=client, viewpoint=points)
    write_las(tmp_path / "a.las", points)
    with pytest.raises(ValueError, match="would replace it"):
        D.orient_tiled([tmp_path / "a.las"], client=client, out_dir=tmp_path)
    with pytest.raises(ValueError, match="would replace it"):  # a.las written as .LAS is a.las
        D.orient_tiled([tmp_path / "a.las"], client=client, out_dir=tmp_path, out_format=".LAS")
    with pytest.raises(ValueError, match="out_format is for files written to out_dir"):
        D.orient_tiled([tmp_path / "a.las"], client=client, out_format="e57")
    with pytest.raises(ValueError, match="out_format must be one of ply, xyz, las"):
        D.orient_tiled([tmp_path / "a.las"], client=client, out_dir=tmp_path, out_format="ptx")
    with pytest.raises(TypeError, match="out_format must be a format name"):
        D.orient_tiled([tmp_path / "a.las"], client=client, out_dir=tmp_path, out_format=3)
    (tmp_path / "twin").mkdir()
    write_las(tmp_path / "twin" / "a.laz", points)
    with pytest.raises(ValueError, match="same output name"):
        D.orient_tiled([tmp_path / "a.las", tmp_path / "twin" / "a.laz"], client=client,
                       out_dir=tmp_path / "twin", out_format="ply")


def test_missing_dask_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    with pytest.raises(ImportError, match=r'pip install "dipole-rs\[dask\]"'):
        D.orient_tiled(np.zeros((10, 3)))


def test_cli_no_hints_implies_none_on_the_tiles(tmp_path, monkeypatch):
    from dipole_rs.cli import main

    _, files, _ = _terrain_tiles(tmp_path, n=4_000)
    seen = {}

    def orient_tiled(inputs, **kwargs):
        seen.update(kwargs)
        return None, {"points": 0, "points_written": 0, "tiles": 0, "timings": {"total": 0.0}, "points_per_second": 1.0}

    monkeypatch.setattr(D, "orient_tiled", orient_tiled)
    out = tmp_path / "out"
    out.mkdir()
    assert main([str(f) for f in files] + ["--out-dir", str(out), "--no-hints", "-q"]) == 0
    assert seen["implied_hints"] is False and "up" not in seen
    assert "implied_hints" in D.TILE_OPTIONS


@pytest.fixture(scope="module")
def shuffled_room_scan():
    """A room scanned from inside, in the scanner's coordinates, its rows shuffled (as a cloud
    re-sorted after the scan is: a sample of its rows then keeps no lattice of rays)."""
    from dipole_rs import captures

    scan = captures.terrestrial_scan(captures.room_scene(seed=1), (-1.5, 1.0, 1.2), step_deg=0.8, seed=1)
    order = np.random.default_rng(1).permutation(len(scan.points))
    return scan.points[order], scan.normals[order]


def test_a_room_scanned_from_inside_faces_its_scanner_when_tiled(client, tmp_path, monkeypatch, shuffled_room_scan):
    from dipole_rs.io import write_point_cloud

    points, truth = shuffled_room_scan
    # A sample of a tenth, as a large scan's global sample is a small share of it; the capture
    # cones sized for this cloud.
    monkeypatch.setattr(D, "GLOBAL_SAMPLE", 8_000)
    monkeypatch.setattr(D, "CAPTURE_CONE_POINTS", 2_000)
    write_point_cloud(tmp_path / "room.ply", points, None)
    for source in (points, [tmp_path / "room.ply"]):
        normals, report = D.orient_tiled(source, tile_size=20_000, client=client, return_report=True, **OPTIONS)
        normals = normals if isinstance(normals, np.ndarray) else normals[0]
        assert report["tiles"] == 4
        assert report["sample"]["stats"]["implied_hint"] == {"viewpoint": [0.0, 0.0, 0.0]}
        assert {g["rule"] for g in report["groups"]} == {"sample"}
        assert agreement(normals, truth) >= 0.99
    # Without the cones the sample alone shows no scan, and the winding number turns the room
    # inside out (its air is what it encloses); a given viewpoint still turns it back.
    monkeypatch.setattr(D, "_capture_cones", lambda *args: None)
    normals, report = D.orient_tiled(points, tile_size=20_000, client=client, return_report=True, **OPTIONS)
    assert "implied_hint" not in report["sample"]["stats"]
    assert agreement(normals, truth) <= 0.01
    normals = D.orient_tiled(points, tile_size=20_000, client=client, viewpoint=(0.0, 0.0, 0.0), **OPTIONS)
    assert agreement(normals, truth) >= 0.99


def test_capture_cones_only_where_a_scan_test_could_use_them(shuffled_room_scan, monkeypatch):
    points, _ = shuffled_room_scan
    lo, hi = points.min(axis=0), points.max(axis=0)
    axes, cos_min = D._capture_cones(lo, hi, len(points), 0.1, {})
    assert axes.shape == (D.CAPTURE_CONES, 3)
    np.testing.assert_allclose(np.linalg.norm(axes, axis=1), 1.0)
    assert cos_min == pytest.approx(1 - 2 * D.CAPTURE_CONE_POINTS / len(points))
    # the whole cloud in the sample, the origin outside the bounds, a hint given or refused
    assert D._capture_cones(lo, hi, len(points), 1.0, {}) is None
    assert D._capture_cones(lo + 10, hi + 10, len(points), 0.1, {}) is None
    for options in ({"viewpoint": (0, 0, 0)}, {"up": (0, 0, 1)}, {"implied_hints": False}):
        assert D._capture_cones(lo, hi, len(points), 0.1, options) is None
    # Each cone keeps at most CAPTURE_CONE_MAX points, those nearest its axis, whatever the
    # order of the parts.
    cones = D._capture_cones(lo, hi, len(points), 0.1, {})
    pieces = [D._in_cones(points[:30_000], cones), D._in_cones(points[30_000:], cones)]
    total = sum(len(p[0]) for p in pieces)
    assert 0 < total < len(points)
    capture, normals = D._capture_of(pieces)
    again, _ = D._capture_of(pieces[::-1])
    np.testing.assert_array_equal(capture, again)
    assert len(capture) == total and normals.shape == capture.shape
    # a cone over its cap keeps the points nearest its axis: a narrower cone, at full density
    monkeypatch.setattr(D, "CAPTURE_CONE_MAX", 100)
    inside, cone, closeness = D._in_cones(points, cones)
    capture, _ = D._capture_of([(inside, cone, closeness)])
    expected = np.concatenate([inside[cone == c][np.argsort(-closeness[cone == c])[:100]] for c in np.unique(cone)])
    assert len(capture) == len(expected) < len(inside)
    assert {tuple(p) for p in capture} == {tuple(p) for p in expected}
    # too few points, or all coinciding: no capture (not an error of the cloud)
    assert D._capture_of([(inside[:50], cone[:50], closeness[:50])]) is None
    same = np.repeat(inside[:1], 500, axis=0)
    assert D._capture_of([(same, np.zeros(500, np.int64), np.ones(500))]) is None


def test_the_scan_test_counts_occlusion_edges_on_the_even_sample(shuffled_room_scan, monkeypatch):
    # Narrow cones at full density see a finer angular resolution than an even sample of the
    # whole scan, and fewer occlusion edges: with the even sample as the third array, the
    # test counts them there (what the whole cloud's test would).
    from dipole_rs import hints

    points, normals = shuffled_room_scan
    monkeypatch.setattr(D, "CAPTURE_CONE_POINTS", 500)
    cones = D._capture_cones(points.min(axis=0), points.max(axis=0), len(points), 0.1, {})
    capture = D._capture_of([D._in_cones(points, cones)])
    sample, sample_normals = points[::10], normals[::10]
    labels, areas = np.zeros(len(sample), np.int64), np.ones(len(sample))
    cones_only = hints.scan_statistics(sample, sample_normals, labels, areas, sample=capture)
    with_even = hints.scan_statistics(sample, sample_normals, labels, areas, sample=(*capture, sample))
    assert with_even["occlusion_edges"] == pytest.approx(hints.hidden_share(sample, np.zeros(3)), rel=0.02)
    assert cones_only["occlusion_edges"] < 0.6 * with_even["occlusion_edges"]
    assert {key: value for key, value in cones_only.items() if key != "occlusion_edges"} == {
        key: value for key, value in with_even.items() if key != "occlusion_edges"}


def _write_pcd(path, points, viewpoint):
    """A binary PCD of `points` whose VIEWPOINT is `viewpoint` (PCL's layout)."""
    n = len(points)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
              f"COUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT {' '.join(map(str, viewpoint))} 1 0 0 0\n"
              f"POINTS {n}\nDATA binary\n")
    path.write_bytes(header.encode() + np.ascontiguousarray(points, dtype="<f4").tobytes())


def test_the_files_scan_positions_are_the_tiles_viewpoints(client, tmp_path):
    # A room scanned from two stations, registered (world coordinates), one file per station
    # with its VIEWPOINT: the geometry shows no sensor, so without the positions the winding
    # number turns the closed room inside out.
    from dipole_rs import captures
    from dipole_rs.io import write_point_cloud

    scene = captures.room_scene(seed=1)
    files, truths = [], []
    for name, station in (("a", (-1.5, 1.0, 1.2)), ("b", (1.8, -1.2, 1.6))):
        scan = captures.terrestrial_scan(scene, station, step_deg=2.0, seed=1, scanner_coordinates=False)
        _write_pcd(tmp_path / f"{name}.pcd", scan.points, station)
        files.append(tmp_path / f"{name}.pcd")
        truths.append(scan.normals)
    normals, report = D.orient_tiled(files, tile_size=5_000, client=client, return_report=True, **OPTIONS)
    assert report["file_viewpoints"] is True and report["tiles"] >= 4
    assert {g["rule"] for g in report["groups"]} == {"sample"}
    for got, truth in zip(normals, truths):
        assert agreement(got, truth) >= 0.99
    normals, report = D.orient_tiled(files, tile_size=5_000, client=client, return_report=True,
                                     file_viewpoints=False, **OPTIONS)
    assert report["file_viewpoints"] is False
    assert max(agreement(got, truth) for got, truth in zip(normals, truths)) <= 0.05
    # a file without positions among them: none are used (its points would have no viewpoint)
    write_point_cloud(tmp_path / "c.ply", read_point_cloud(files[1]).points, None)
    _, report = D.orient_tiled([files[0], tmp_path / "c.ply"], tile_size=5_000, client=client, return_report=True,
                               **OPTIONS)
    assert report["file_viewpoints"] is False
    with pytest.raises(TypeError, match="file_viewpoints must be True or False"):
        D.orient_tiled(files, client=client, file_viewpoints="yes")


def test_scan_positions_the_global_sample_ignores_are_ignored_on_every_tile(client, tmp_path):
    # A closed shape in a PCD whose VIEWPOINT sees only its near side: `orient` ignores such a
    # viewpoint on the whole cloud, and so do the tiles (one tile of the far side alone would
    # see nothing hiding it, and face the viewpoint: inward).
    points, truth = bumpy_sphere(40_000, seed=4)
    _write_pcd(tmp_path / "ball.pcd", points, (2.0, 0.0, 0.0))
    normals, report = D.orient_tiled([tmp_path / "ball.pcd"], tile_size=5_000, client=client, return_report=True,
                                     **OPTIONS)
    assert report["file_viewpoints"] is False and "hidden" in report["file_viewpoints_ignored"]
    # No tile was given them (a tile given them decides on its own, and half of them kept it).
    assert not any("ignored_hints" in stats for stats in report["tile_stats"])
    assert report["tiles"] >= 8 and agreement(normals[0], truth) >= 0.999


def test_cli_tiles_use_the_files_scan_positions(tmp_path, capsys):
    import json

    from dipole_rs import captures
    from dipole_rs.cli import main

    scan = captures.terrestrial_scan(captures.room_scene(seed=1), (-1.5, 1.0, 1.2), step_deg=2.0, seed=1,
                                     scanner_coordinates=False)
    _write_pcd(tmp_path / "a.pcd", scan.points, (-1.5, 1.0, 1.2))
    out = tmp_path / "out"
    out.mkdir()
    for extra, used in (([], True), (["--no-hints"], False)):
        report = tmp_path / "r.json"
        assert main([str(tmp_path / "a.pcd"), "--out-dir", str(out), "--dask", "--no-network", "--json", str(report),
                     "--preview", str(tmp_path / "a.png")] + extra) == 0
        err = capsys.readouterr().err
        assert ("viewpoints from the files' scan positions" in err) is used
        written = json.loads(report.read_text())
        assert written["file_viewpoints"] is used
        facing = agreement(read_point_cloud(out / "a.pcd").normals, scan.normals)
        assert facing >= 0.99 if used else facing <= 0.05
        # The preview of the tiles' sample: the scanner's panorama and the cut axis views when
        # its position oriented the room (one station: one viewpoint), the axis views if not.
        preview = written["preview"]
        assert preview["path"] == str(tmp_path / "a.png") and preview["drawn"] == len(scan.points)
        if used:
            assert preview["views"] == ["panorama", "front", "back", "side"] and preview["cut_at"] == [-1.5, 1.0, 1.2]
        else:
            assert preview["views"] == ["front", "side", "top", "oblique"] and preview["cut_at"] is None
    from PIL import Image

    with Image.open(tmp_path / "a.png") as image:
        assert image.size == (1200, 1000)


def test_an_e57_of_two_stations_faces_them_tiled(client, tmp_path):
    # One E57 file, two scans in their scanners' coordinates with their poses: split into
    # tiles, every point is oriented towards its own station, and the E57 written back.
    pye57 = pytest.importorskip("pye57")
    from dipole_rs import captures

    scene = captures.room_scene(seed=1)
    path = tmp_path / "site.e57"
    writer = pye57.E57(str(path), mode="w")
    truths = []
    for index, station in enumerate(((-1.5, 1.0, 1.2), (1.8, -1.2, 1.6))):
        scan = captures.terrestrial_scan(scene, station, step_deg=2.0, seed=1)  # scanner coordinates
        writer.write_scan_raw({"cartesianX": scan.points[:, 0], "cartesianY": scan.points[:, 1],
                               "cartesianZ": scan.points[:, 2]}, name=f"station {index}",
                              rotation=np.array([1.0, 0.0, 0.0, 0.0]), translation=np.asarray(station, float))
        truths.append(scan.normals)
    writer.close()
    truth = np.concatenate(truths)
    out = tmp_path / "out"
    out.mkdir()
    _, report = D.orient_tiled([path], tile_size=5_000, client=client, out_dir=out, return_report=True, **OPTIONS)
    assert report["file_viewpoints"] is True and report["tiles"] >= 4
    written = read_point_cloud(out / "site.e57")
    assert written.format == "e57" and len(written.points) == len(truth)
    np.testing.assert_array_equal(written.viewpoints, read_point_cloud(path).viewpoints)
    assert agreement(written.normals, truth) >= 0.99
