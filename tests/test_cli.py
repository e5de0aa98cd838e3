"""Tests of the dipole-rs-cli command (subprocess and in-process)."""

from __future__ import annotations

import io as stdio
import os
import subprocess
import sys
import time

import numpy as np
import pytest

import dipole_rs
from dipole_rs import cli
from dipole_rs.io import read_point_cloud, write_point_cloud

N = 1500
CENTRE = np.array([1.0, -2.0, 0.5])


def sphere(n=N, seed=0):
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return CENTRE + 2.0 * directions, directions


def colours(n=N):
    rng = np.random.default_rng(1)
    return {
        "red": rng.integers(0, 256, n).astype(np.uint8),
        "green": rng.integers(0, 256, n).astype(np.uint8),
        "blue": rng.integers(0, 256, n).astype(np.uint8),
        "label": rng.integers(-5, 5, n).astype(np.int32),
    }


@pytest.fixture
def ply_sphere(tmp_path):
    points, _ = sphere()
    path = tmp_path / "ball.ply"
    write_point_cloud(path, points, None, colours(), coord_dtype=np.float32)
    return path


@pytest.fixture
def xyz_sphere(tmp_path):
    points, _ = sphere()
    path = tmp_path / "ball.xyz"
    path.write_text("# a sphere\n" + "\n".join(" ".join(repr(float(v)) for v in p)
                                                for p in points) + "\n")
    return path


def outward_fraction(cloud):
    normals = cloud.normals
    return float(np.mean(np.einsum("ij,ij->i", normals, cloud.points - CENTRE) > 0))


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "dipole_rs.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=600)


def one_line_error(stderr):
    """The error line: the last one, alone among stage lines."""
    lines = stderr.strip().splitlines()
    assert lines and lines[-1].startswith("dipole-rs-cli: error: "), stderr
    assert all(line.startswith("[dipole-rs] ") for line in lines[:-1]), stderr
    return lines[-1]


def models_available():
    from dipole_rs.network import default_models_dir

    return any(default_models_dir().glob("*.onnx"))


# ------------------------------------------------------------------ success paths


def test_subprocess_ply_round_trip(ply_sphere):
    result = run_cli(ply_sphere, "--no-network")
    assert result.returncode == 0, result.stderr
    output = ply_sphere.with_name("ball.oriented.ply")
    cloud = read_point_cloud(output)
    original = read_point_cloud(ply_sphere)
    assert cloud.format == "ply-binary_little_endian"
    assert np.array_equal(cloud.points, original.points)
    assert cloud.coord_dtype == np.float32
    assert list(cloud.properties) == ["red", "green", "blue", "label", "nx", "ny", "nz"]
    for name, values in original.properties.items():
        assert cloud.properties[name].dtype == values.dtype
        assert np.array_equal(cloud.properties[name], values)
    assert outward_fraction(cloud) >= 0.99
    assert np.allclose(np.linalg.norm(cloud.normals, axis=1), 1, atol=1e-5)
    for stage in ("read", "write"):
        assert f"[dipole-rs] {stage}" in result.stderr
    assert " s\n" in result.stderr


def test_main_xyz_round_trip(xyz_sphere, capsys):
    assert cli.main([str(xyz_sphere), "--no-network"]) == 0
    cloud = read_point_cloud(xyz_sphere.with_name("ball.oriented.ply"))
    assert np.array_equal(cloud.points, read_point_cloud(xyz_sphere).points)
    assert cloud.coord_dtype == np.float64
    assert list(cloud.properties) == ["nx", "ny", "nz"]
    assert outward_fraction(cloud) >= 0.99
    err = capsys.readouterr().err
    assert "[dipole-rs] read" in err and "wrote 1500 points" in err


def test_main_xyz_output_and_options(ply_sphere, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("RAYON_NUM_THREADS", "unset-by-test")
    output = tmp_path / "out.xyz"
    code = cli.main([str(ply_sphere), "-o", str(output), "--no-network", "--normals", "pca",
                     "--k", "12", "--threads", "2", "--quiet"])
    assert code == 0
    assert os.environ["RAYON_NUM_THREADS"] == "2"
    assert capsys.readouterr().err == ""
    cloud = read_point_cloud(output)
    assert cloud.format == "xyz"
    assert outward_fraction(cloud) >= 0.99


def test_keep_orients_the_files_normals(tmp_path):
    points, directions = sphere()
    signs = np.where(np.random.default_rng(2).random(N) < 0.5, -1.0, 1.0)
    path = tmp_path / "signed.ply"
    write_point_cloud(path, points, directions * signs[:, None], {"label": np.arange(N)})
    assert cli.main([str(path), "--no-network", "--normals", "keep", "--quiet"]) == 0
    cloud = read_point_cloud(tmp_path / "signed.oriented.ply")
    assert outward_fraction(cloud) >= 0.99
    # Kept normals are only re-signed, not re-estimated.
    assert np.allclose(np.abs(np.einsum("ij,ij->i", cloud.normals, directions)), 1, atol=1e-5)
    assert np.array_equal(cloud.properties["label"], np.arange(N))


def test_keep_without_normals_fails(ply_sphere, capsys):
    assert cli.main([str(ply_sphere), "--normals", "keep", "--no-network"]) == 2
    assert "no nx, ny, nz" in one_line_error(capsys.readouterr().err)
    assert not ply_sphere.with_name("ball.oriented.ply").exists()


def test_a_line_is_refused_in_the_cli_terms(tmp_path, capsys):
    """A cloud on one line has no normals to estimate: the refusal names the CLI's way out
    (the file's own normals, signs only), no output is written, and that way works."""
    t = np.linspace(0.0, 1.0, 100)
    line, with_normals = tmp_path / "line.xyz", tmp_path / "line_normals.xyz"
    np.savetxt(line, np.c_[t, t, t])
    np.savetxt(with_normals, np.c_[t, t, t, np.tile([1.0, -1.0, 0.0], (100, 1))])
    out = tmp_path / "out.ply"
    assert cli.main([str(line), "-o", str(out), "--no-network"]) == 2
    error = one_line_error(capsys.readouterr().err)
    assert "lie on one line" in error and "--normals keep" in error and "normals=" not in error
    assert not out.exists()
    assert cli.main([str(with_normals), "--normals", "keep", "-o", str(out), "--no-network"]) == 0
    assert out.exists()


def test_overwrites_a_distinct_existing_output(ply_sphere, capsys):
    output = ply_sphere.with_name("ball.oriented.ply")
    output.write_bytes(b"old")
    assert cli.main([str(ply_sphere), "--no-network", "-q"]) == 0
    assert outward_fraction(read_point_cloud(output)) >= 0.99


@pytest.mark.skipif(not models_available(), reason="no network ensemble shipped in this build")
def test_network_flag_uses_the_ensemble(ply_sphere):
    result = run_cli(ply_sphere, "-q", "--network")
    assert result.returncode == 0, result.stderr
    assert outward_fraction(read_point_cloud(ply_sphere.with_name("ball.oriented.ply"))) >= 0.99


# ------------------------------------------------------------------ errors


def test_missing_file_subprocess(tmp_path):
    result = run_cli(tmp_path / "nope.ply")
    assert result.returncode == 2
    assert "not found" in one_line_error(result.stderr)
    assert os.listdir(tmp_path) == []


def test_missing_file_main(tmp_path, capsys):
    assert cli.main([str(tmp_path / "nope.xyz")]) == 2
    assert "nope.xyz" in one_line_error(capsys.readouterr().err)


@pytest.mark.parametrize("name, content", [
    ("bad.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n"),
    ("bad.ply", b"not a ply\n"),
    ("bad.xyz", b"1 2 3\n4 five 6\n"),
    ("bad.xyz", b"1 2\n"),
    ("nan.xyz", b"0 0 0\n1 0 0\nnan 1 0\n0 0 1\n"),
    ("same.xyz", b"1 1 1\n1 1 1\n1 1 1\n1 1 1\n"),
    ("empty.xyz", b"# nothing\n"),
])
def test_bad_file_gives_one_line_and_no_output(tmp_path, capsys, name, content):
    path = tmp_path / name
    path.write_bytes(content)
    assert cli.main([str(path), "--no-network"]) == 2
    line = one_line_error(capsys.readouterr().err)
    assert len(line) < 400
    assert os.listdir(tmp_path) == [name]


def test_bad_file_subprocess(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n"
                     b"property float x\nproperty float y\nproperty float z\nend_header\n1234")
    result = run_cli(path, "-o", tmp_path / "out.ply")
    assert result.returncode == 2
    assert "truncated" in one_line_error(result.stderr)
    assert os.listdir(tmp_path) == ["bad.ply"]


def test_input_is_output_is_refused(ply_sphere, capsys):
    before = ply_sphere.read_bytes()
    assert cli.main([str(ply_sphere), "-o", str(ply_sphere), "--no-network"]) == 2
    assert "--overwrite" in one_line_error(capsys.readouterr().err)
    assert ply_sphere.read_bytes() == before
    relative = os.path.relpath(ply_sphere)
    result = run_cli(ply_sphere, "-o", relative, "--no-network")
    assert result.returncode == 2
    one_line_error(result.stderr)
    assert ply_sphere.read_bytes() == before
    assert os.listdir(ply_sphere.parent) == ["ball.ply"]


def test_input_is_output_with_overwrite(ply_sphere):
    assert cli.main([str(ply_sphere), "-o", str(ply_sphere), "--overwrite", "--no-network",
                     "-q"]) == 0
    cloud = read_point_cloud(ply_sphere)
    assert outward_fraction(cloud) >= 0.99
    assert np.array_equal(cloud.properties["red"], colours()["red"])
    assert os.listdir(ply_sphere.parent) == ["ball.ply"]


def test_bad_options(ply_sphere, capsys):
    assert cli.main([str(ply_sphere), "--k", "1"]) == 2
    one_line_error(capsys.readouterr().err)
    assert cli.main([str(ply_sphere), "--threads", "0"]) == 2
    one_line_error(capsys.readouterr().err)
    assert cli.main([str(ply_sphere), "--normals", "magic"]) == 2  # argparse usage error
    assert cli.main(["--help"]) == 0
    assert not ply_sphere.with_name("ball.oriented.ply").exists()


def test_output_into_missing_directory(ply_sphere, tmp_path, capsys):
    assert cli.main([str(ply_sphere), "-o", str(tmp_path / "no" / "out.ply"),
                     "--no-network"]) == 2
    err = capsys.readouterr().err
    assert "directory" in one_line_error(err)
    assert "prepare" not in err  # refused before the (long) orientation


def test_interrupt_leaves_no_output(ply_sphere, monkeypatch, capsys):
    def interrupted(points, normals=None, **kwargs):
        kwargs["progress"]("prepare", 0.5)
        raise KeyboardInterrupt

    monkeypatch.setattr(dipole_rs, "orient_detailed", interrupted)
    assert cli.main([str(ply_sphere)]) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == "dipole-rs-cli: interrupted"
    assert os.listdir(ply_sphere.parent) == ["ball.ply"]


def test_interrupt_during_write_leaves_no_output(ply_sphere, monkeypatch, capsys):
    from dipole_rs import io

    def interrupted_write(path, write):
        raise KeyboardInterrupt

    monkeypatch.setattr(io, "_atomic_write", interrupted_write)
    assert cli.main([str(ply_sphere), "--no-network"]) == 130
    assert os.listdir(ply_sphere.parent) == ["ball.ply"]


def test_library_error_is_one_line(ply_sphere, monkeypatch, capsys):
    def failing(points, normals=None, **kwargs):
        raise dipole_rs.DipoleRsError("cannot orient\nthis cloud")

    monkeypatch.setattr(dipole_rs, "orient_detailed", failing)
    assert cli.main([str(ply_sphere)]) == 2
    assert one_line_error(capsys.readouterr().err).endswith("cannot orient this cloud")


# ------------------------------------------------------------------ progress display


class FakeTTY(stdio.StringIO):
    def isatty(self):
        return True


def test_progress_lines_and_bar():
    now = [0.0]
    stream = FakeTTY()
    progress = cli.Progress(stream, interval=None, clock=lambda: now[0])
    progress("read", 0.0)
    now[0] = 0.5
    progress("read", 1.0)
    progress("prepare", 0.0)
    now[0] = 3.0
    progress("prepare", 0.5)  # past 2 s on a terminal: a bar
    assert "\r[dipole-rs] prepare" in stream.getvalue() and "50%" in stream.getvalue()
    now[0] = 4.0
    progress("coherence", 0.0)  # a new stage ends the previous one
    progress.close()
    lines = [line.strip("\r ") for line in stream.getvalue().replace("\r", "\n").splitlines()]
    timed = [line for line in lines if line.endswith(" s") and "[" not in line[11:]]
    assert timed == ["[dipole-rs] read                0.50 s", "[dipole-rs] prepare             3.50 s",
                     "[dipole-rs] coherence           0.00 s"]
    assert [stage for stage, _ in progress.timings] == ["read", "prepare", "coherence"]


def test_progress_quiet_and_not_a_tty():
    now = [0.0]
    quiet = stdio.StringIO()
    progress = cli.Progress(quiet, enabled=False, interval=None, clock=lambda: now[0])
    progress("prepare", 0.0)
    now[0] = 5.0
    progress("prepare", 1.0)
    assert quiet.getvalue() == ""
    plain = stdio.StringIO()
    progress = cli.Progress(plain, interval=None, clock=lambda: now[0])
    progress("prepare", 0.0)
    now[0] = 10.0
    progress("prepare", 0.7)
    assert plain.getvalue() == ""  # no bar on a pipe
    progress("prepare", 1.0)
    assert plain.getvalue() == "[dipole-rs] prepare             5.00 s\n"


def test_progress_bar_ticks_during_a_silent_stage():
    stream = FakeTTY()
    progress = cli.Progress(stream, bar_after=0.0, interval=0.01)
    progress("propagation", 0.0)
    deadline = time.monotonic() + 5
    while stream.getvalue().count("\r[dipole-rs] propagation") < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    progress.close()
    text = stream.getvalue()
    assert text.count("\r[dipole-rs] propagation") >= 3  # redrawn without being called
    assert text.endswith(" s\n") and "[dipole-rs] propagation " in text.splitlines()[-1]
    assert progress._thread is None
