"""Build the Linux wheel locally and time a fresh install from it (no Rust toolchain on PATH).

    python bench/wheel.py                       # build (maturin + zig, manylinux_2_28), then time
    python bench/wheel.py --wheel dist/X.whl    # time an existing wheel
    python bench/wheel.py --inspect dist/*.whl  # only check wheels (size, models, tags); no install

Steps, each reported with its wall time:

1. **build** (not part of the install figure): ``maturin build --release --locked --strip --zig
   --compatibility manylinux_2_28`` into a temporary folder (on macOS/Windows a plain build).
   Cargo's artefacts go to ``target/wheel`` so that repeated runs compile incrementally and the
   development build in ``target/`` is left alone. Needs the ``release`` extra
   (``pip install "dipole-rs[release]"``: maturin, ziglang, auditwheel).
2. **inspect**: the wheel's size (limit 20 MB), its tags (abi3), that it carries the compiled
   core, the ONNX members and ``card.json`` byte for byte as in ``python/dipole_rs/models``, its
   metadata version against ``Cargo.toml``, and on Linux the tag ``auditwheel show`` names
   (no newer than manylinux_2_28).
3. **download** (excluded from the timing): the runtime dependencies (numpy, onnxruntime,
   trimesh) into a local wheelhouse with ``pip download --only-binary :all:``.
4. **timed, end to end**: a fresh venv; ``pip install --no-index --find-links WHEELHOUSE
   --only-binary :all:`` of the wheel, with every directory holding cargo/rustc/rustup taken
   off PATH, the CARGO*/RUSTUP*/RUSTC* variables removed and pip's own configuration ignored
   (so nothing can be compiled or fetched); then ``dipole-rs-cli data/sample/spot.ply -o
   out.ply`` in that venv, from a folder outside the checkout.
5. **verify** (not timed): the venv imports dipole_rs and its compiled core from its own
   site-packages (not this checkout's editable install), the output has a unit normal per
   input point, and ``dipole-rs-cli --version`` names the package and model versions.

Writes ``bench/results/wheel.md`` and ``wheel.json`` (through a temporary file and an atomic
rename) unless ``--no-write``; exits 1 if a check fails or the end-to-end time misses
``--target`` seconds (30 by default).
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
SAMPLE = REPO / "data" / "sample" / "spot.ply"
MODELS = REPO / "python" / "dipole_rs" / "models"
CARGO_TOML = REPO / "Cargo.toml"

#: The wheel size limit (bytes): models included, well under PyPI's default 100 MB.
MAX_WHEEL_BYTES = 20 * 1000 * 1000
#: The newest glibc a Linux wheel may require (manylinux_2_28: RHEL 8, Debian 10, Ubuntu 18.10).
MAX_GLIBC = (2, 28)
#: Executables whose directories are taken off PATH for the timed install.
RUST_TOOLS = ("cargo", "rustc", "rustup")
#: Environment variable prefixes removed for the timed install.
RUST_ENV_PREFIXES = ("CARGO", "RUSTUP", "RUSTC", "RUSTFLAGS", "RUSTDOCFLAGS")


class BenchError(RuntimeError):
    """A step failed; the message says which and why."""


# --------------------------------------------------------------------------------------------
# Small helpers


def _run(cmd, *, env=None, cwd=None, what, timeout=1800):
    """Run ``cmd``; returns (stdout, seconds). Raises BenchError with the output's tail."""
    start = time.perf_counter()
    try:
        proc = subprocess.run([str(c) for c in cmd], env=env, cwd=cwd, capture_output=True,
                              text=True, timeout=timeout)
    except FileNotFoundError as error:
        raise BenchError(f"{what}: {error}") from error
    except subprocess.TimeoutExpired as error:
        raise BenchError(f"{what}: timed out after {timeout} s") from error
    seconds = time.perf_counter() - start
    if proc.returncode != 0:
        tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-25:])
        raise BenchError(f"{what} failed (exit {proc.returncode}):\n{tail}")
    return proc.stdout + proc.stderr, seconds


def cargo_version(path=CARGO_TOML):
    """The ``[package]`` version of ``Cargo.toml`` (the project's one version)."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python < 3.11
        import tomli as tomllib
    with open(path, "rb") as handle:
        return tomllib.load(handle)["package"]["version"]


def _sha256(data):
    return hashlib.sha256(data).hexdigest()


def _atomic_write(path, text):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _fmt_s(seconds):
    return "—" if seconds is None else f"{seconds:.2f} s"


def venv_bin(venv):
    """The scripts folder of a venv (``bin``, or ``Scripts`` on Windows)."""
    return Path(venv) / ("Scripts" if os.name == "nt" else "bin")


def venv_python(venv):
    return venv_bin(venv) / ("python.exe" if os.name == "nt" else "python")


def toolchain_free_env(base=None):
    """A copy of the environment with no Rust toolchain reachable and pip's config ignored.

    Every PATH entry that holds cargo, rustc or rustup (or lies under ``.cargo``/``.rustup``)
    is dropped, and so is every CARGO*/RUSTUP*/RUSTC* variable. pip is pointed at an empty
    configuration (``PIP_CONFIG_FILE`` = the null device) and every other ``PIP_*`` variable is
    dropped, so the install sees only the command line: the local wheelhouse and no index.

    Returns
    -------
    env : dict of str to str
    removed : list of str
        The PATH entries taken off.
    """
    env = dict(os.environ if base is None else base)
    exe = ".exe" if os.name == "nt" else ""
    kept, removed = [], []
    for entry in env.get("PATH", "").split(os.pathsep):
        if not entry:
            continue
        parts = {p.lower() for p in Path(entry).parts}
        has_tool = any(os.path.isfile(os.path.join(entry, tool + exe)) for tool in RUST_TOOLS)
        if has_tool or {".cargo", ".rustup"} & parts:
            if entry not in removed:
                removed.append(entry)
        else:
            kept.append(entry)
    env["PATH"] = os.pathsep.join(kept)
    for name in list(env):
        if name.upper().startswith(RUST_ENV_PREFIXES) or name.upper().startswith("PIP_"):
            del env[name]
    env["PIP_CONFIG_FILE"] = os.devnull
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    for tool in RUST_TOOLS:
        found = shutil.which(tool, path=env["PATH"])
        if found:
            raise BenchError(f"could not take {tool} off PATH (still found at {found})")
    return env, removed


# --------------------------------------------------------------------------------------------
# Build and inspect


def build_wheel(out_dir, *, target_dir, compatibility="manylinux_2_28"):
    """Build the release wheel with maturin into ``out_dir``; returns (path, seconds).

    On Linux the build links with zig against glibc ``compatibility`` (manylinux), so the
    wheel runs on any distribution at least that new; elsewhere it is maturin's plain build.
    """
    if importlib.util.find_spec("maturin") is None:
        raise BenchError('maturin is not installed: pip install "dipole-rs[release]"')
    cmd = [sys.executable, "-m", "maturin", "build", "--release", "--locked", "--strip",
           "--manifest-path", CARGO_TOML, "--out", out_dir, "--target-dir", target_dir]
    env = dict(os.environ)
    if sys.platform.startswith("linux"):
        try:
            import ziglang
        except ModuleNotFoundError as error:
            raise BenchError('ziglang is not installed (the manylinux linker): '
                             'pip install "dipole-rs[release]"') from error
        cmd += ["--zig", "--compatibility", compatibility]
        # The package's own zig first on PATH, so maturin cannot pick up another one.
        env["PATH"] = os.pathsep.join([str(Path(ziglang.__file__).parent), env.get("PATH", "")])
    out, seconds = _run(cmd, cwd=REPO, env=env, what="maturin build")
    wheels = sorted(Path(out_dir).glob("*.whl"))
    if len(wheels) != 1:
        raise BenchError(f"maturin build left {len(wheels)} wheels in {out_dir}:\n{out[-2000:]}")
    return wheels[0], seconds


def _glibc_of_tag(tag):
    """(major, minor) glibc of a manylinux platform tag, or None for other tags."""
    legacy = {"manylinux1": (2, 5), "manylinux2010": (2, 12), "manylinux2014": (2, 17)}
    for name, glibc in legacy.items():
        if tag.startswith(name + "_"):
            return glibc
    match = re.match(r"manylinux_(\d+)_(\d+)_", tag)
    return (int(match.group(1)), int(match.group(2))) if match else None


def auditwheel_tag(wheel):
    """The platform tag ``auditwheel show`` finds the wheel consistent with (Linux only).

    Returns
    -------
    str or None
        e.g. ``"manylinux_2_17_x86_64"``; None when auditwheel is not installed.
    """
    if importlib.util.find_spec("auditwheel") is None:
        return None
    out, _ = _run([sys.executable, "-m", "auditwheel", "show", wheel], what="auditwheel show")
    match = re.search(r'following platform tag:\s*"([^"]+)"', " ".join(out.split()))
    if not match:
        raise BenchError(f"auditwheel show named no platform tag:\n{out[-1500:]}")
    return match.group(1)


def inspect_wheel(wheel, *, audit=True):
    """Check a built wheel; returns a dict of facts with a ``problems`` list (empty when fine).

    Parameters
    ----------
    wheel : str or Path
        The ``.whl`` file.
    audit : bool, optional
        Run ``auditwheel show`` on Linux wheels (when auditwheel is installed).
    """
    wheel = Path(wheel)
    if not wheel.is_file() or not zipfile.is_zipfile(wheel):
        raise BenchError(f"{wheel}: not a wheel (no such file, or not a zip archive)")
    problems = []
    size = wheel.stat().st_size
    if size > MAX_WHEEL_BYTES:
        problems.append(f"wheel is {size / 1e6:.1f} MB, over the {MAX_WHEEL_BYTES / 1e6:.0f} MB limit")
    if "-abi3-" not in wheel.name:
        problems.append(f"{wheel.name} is not an abi3 wheel")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        core = sorted(n for n in names if re.fullmatch(r"dipole_rs/_core[^/]*\.(so|pyd)", n))
        if not core:
            problems.append("no compiled core dipole_rs/_core*.so|.pyd in the wheel")
        shipped = sorted(p for p in MODELS.iterdir() if p.suffix == ".onnx" or p.name == "card.json")
        models = []
        for source in shipped:
            name = f"dipole_rs/models/{source.name}"
            if name not in names:
                problems.append(f"{name} is missing from the wheel")
                continue
            data = archive.read(name)
            if _sha256(data) != _sha256(source.read_bytes()):
                problems.append(f"{name} differs from {source.relative_to(REPO)}")
            models.append({"name": source.name, "bytes": len(data)})
        if not any(m["name"].endswith(".onnx") for m in models):
            problems.append("no ONNX model in the wheel")
        dist_info = sorted({n.split("/")[0] for n in names if n.split("/")[0].endswith(".dist-info")})
        metadata = archive.read(f"{dist_info[0]}/METADATA").decode() if dist_info else ""
        wheel_file = archive.read(f"{dist_info[0]}/WHEEL").decode() if dist_info else ""
        entry_points = (archive.read(f"{dist_info[0]}/entry_points.txt").decode()
                        if dist_info and f"{dist_info[0]}/entry_points.txt" in names else "")
    version = re.search(r"^Version: (.+)$", metadata, re.M)
    version = version.group(1).strip() if version else None
    expected = cargo_version()
    if version != expected:
        problems.append(f"wheel metadata version {version} != Cargo.toml version {expected}")
    if "dipole-rs-cli" not in entry_points:
        problems.append("the wheel does not install the dipole-rs-cli command")
    tags = re.findall(r"^Tag: (.+)$", wheel_file, re.M)
    facts = {"wheel": wheel.name, "bytes": size, "version": version, "tags": tags,
             "core": core, "models": models, "auditwheel_tag": None, "problems": problems}
    if audit and "linux" in wheel.name:
        facts["auditwheel_tag"] = tag = auditwheel_tag(wheel)
        if tag is None:
            problems.append('auditwheel is not installed: pip install "dipole-rs[release]"')
        else:
            glibc = _glibc_of_tag(tag)
            if glibc is None or glibc > MAX_GLIBC:
                problems.append(f"auditwheel: {tag} is not manylinux_2_28 or older")
    return facts


# --------------------------------------------------------------------------------------------
# Fresh install


_VERIFY = r"""
import json, sys
from pathlib import Path
import numpy as np
import dipole_rs, dipole_rs._core
from dipole_rs.io import read_point_cloud
prefix = Path(sys.prefix).resolve()
out = read_point_cloud(sys.argv[1])
src = read_point_cloud(sys.argv[2])
norms = np.linalg.norm(out.normals.astype(np.float64), axis=1)
print(json.dumps({
    "version": dipole_rs.__version__,
    "package_in_venv": prefix in Path(dipole_rs.__file__).resolve().parents,
    "core_in_venv": prefix in Path(dipole_rs._core.__file__).resolve().parents,
    "core": Path(dipole_rs._core.__file__).name,
    "points_in": len(src.points), "points_out": len(out.points),
    "unit_normals": bool(np.all(np.abs(norms - 1) < 1e-3)),
}))
"""


def time_fresh_install(wheel, work):
    """Download deps (untimed), then time venv + offline install + the sample cloud run.

    Returns
    -------
    dict
        Seconds per stage (``venv``, ``install``, ``run``, ``total``), the download seconds,
        the PATH entries removed, the verification facts and the ``--version`` line.
    """
    work = Path(work)
    wheelhouse = work / "wheelhouse"
    _, download_s = _run([sys.executable, "-m", "pip", "download", "--only-binary", ":all:",
                          "--dest", wheelhouse, wheel], what="pip download (runtime deps)")
    env, removed = toolchain_free_env()
    venv = work / "venv"
    run_dir = work / "run"
    run_dir.mkdir()
    output = run_dir / "out.ply"
    t0 = time.perf_counter()
    _, venv_s = _run([sys.executable, "-m", "venv", venv], env=env, what="python -m venv")
    _, install_s = _run([venv_python(venv), "-m", "pip", "install", "--no-index", "--find-links",
                         wheelhouse, "--only-binary", ":all:", wheel], env=env,
                        what="pip install (offline, no Rust toolchain)")
    cli = venv_bin(venv) / ("dipole-rs-cli.exe" if os.name == "nt" else "dipole-rs-cli")
    run_log, run_s = _run([cli, SAMPLE, "-o", output], env=env, cwd=run_dir,
                          what="dipole-rs-cli on the sample cloud")
    total_s = time.perf_counter() - t0
    facts, _ = _run([venv_python(venv), "-c", _VERIFY, output, SAMPLE], env=env, cwd=run_dir,
                    what="verify the installed package")
    verify = json.loads(facts.strip().splitlines()[-1])
    version_line, _ = _run([cli, "--version"], env=env, cwd=run_dir, what="dipole-rs-cli --version")
    listing, _ = _run([venv_python(venv), "-m", "pip", "list", "--format=json"], env=env,
                      what="pip list")
    installed = {p["name"]: p["version"] for p in json.loads(listing.strip().splitlines()[-1])}
    return {"download_s": download_s, "venv_s": venv_s, "install_s": install_s, "run_s": run_s,
            "total_s": total_s, "path_removed": removed, "verify": verify,
            "version_line": version_line.strip(), "cli_log": run_log.strip().splitlines(),
            "installed": installed}


def verify_problems(result, expected_version):
    """What the verification of the fresh venv found wrong (empty list when all is well)."""
    v = result["verify"]
    problems = []
    if not (v["package_in_venv"] and v["core_in_venv"]):
        problems.append("the venv imported dipole_rs from outside itself (not the wheel)")
    if v["points_out"] != v["points_in"]:
        problems.append(f"output has {v['points_out']} points, the sample {v['points_in']}")
    if not v["unit_normals"]:
        problems.append("output normals are not unit length")
    if v["version"] != expected_version:
        problems.append(f"installed __version__ {v['version']} != Cargo.toml {expected_version}")
    if expected_version not in result["version_line"] or "model v" not in result["version_line"]:
        problems.append(f"--version printed {result['version_line']!r}")
    return problems


# --------------------------------------------------------------------------------------------
# Report


def report(facts, build_s, result, problems, target_s, fresh_target=None):
    build_kind = {True: ", fresh cargo target", False: ", incremental", None: ""}[fresh_target]
    lines = ["# Wheel: build and fresh install",
             "",
             f"{time.strftime('%Y-%m-%d %H:%M:%S')}; {platform.platform()}; Python "
             f"{platform.python_version()}; {os.cpu_count()} CPUs; load average "
             f"{[round(x, 2) for x in os.getloadavg()] if hasattr(os, 'getloadavg') else '—'}",
             "",
             "| step | time |", "| :--- | ---: |",
             "| build (`maturin build --release --locked --strip --zig --compatibility "
             f"manylinux_2_28`{build_kind}) | "
             f"{_fmt_s(build_s) if build_s is not None else 'given wheel'} |",
             f"| download runtime deps into a wheelhouse (not counted) | {_fmt_s(result['download_s'])} |",
             f"| fresh venv | {_fmt_s(result['venv_s'])} |",
             f"| `pip install --no-index` of the wheel, no Rust on PATH | {_fmt_s(result['install_s'])} |",
             f"| `dipole-rs-cli data/sample/spot.ply -o out.ply` (first run) | {_fmt_s(result['run_s'])} |",
             f"| **end to end** (venv + install + run; target < {target_s:.0f} s) | "
             f"**{_fmt_s(result['total_s'])}** |",
             "",
             "| wheel | size | tags | auditwheel show | models inside |",
             "| :--- | ---: | :--- | :--- | :--- |",
             f"| `{facts['wheel']}` | {facts['bytes'] / 1e6:.2f} MB | {', '.join(facts['tags'])} | "
             f"{facts['auditwheel_tag'] or '—'} | "
             f"{', '.join(m['name'] for m in facts['models'])} |",
             "",
             f"`--version`: `{result['version_line']}`. PATH entries removed for the install: "
             f"{', '.join(f'`{p}`' for p in result['path_removed']) or 'none'}; CARGO*/RUSTUP* "
             f"variables and pip's configuration dropped; install with `--only-binary :all:`. "
             f"Installed: {', '.join(f'{n} {v}' for n, v in sorted(result['installed'].items()))}.",
             "",
             "Result: " + ("all checks passed." if not problems else
                           "FAILED: " + "; ".join(problems))]
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--wheel", type=Path, help="time this wheel instead of building one")
    parser.add_argument("--inspect", type=Path, nargs="+", metavar="WHEEL",
                        help="only check these wheels (size, models, tags, auditwheel) and exit")
    parser.add_argument("--out-dir", type=Path,
                        help="keep the built wheel here (default: a temporary folder)")
    parser.add_argument("--target-dir", type=Path, default=REPO / "target" / "wheel",
                        help="cargo target folder for the build (default: target/wheel)")
    parser.add_argument("--compatibility", default="manylinux_2_28",
                        help="manylinux policy for the Linux build (default: manylinux_2_28)")
    parser.add_argument("--target", type=float, default=30.0,
                        help="seconds the end-to-end install + run must stay under (default: 30)")
    parser.add_argument("--no-write", action="store_true", help="print only; no result files")
    args = parser.parse_args(argv)

    try:
        if args.inspect:
            bad = 0
            for wheel in args.inspect:
                facts = inspect_wheel(wheel)
                print(json.dumps(facts, indent=1))
                bad += bool(facts["problems"])
            return 1 if bad else 0
        if not SAMPLE.exists():
            raise BenchError(f"sample cloud missing: {SAMPLE}")
        with tempfile.TemporaryDirectory(prefix="dipole-wheel-") as tmp:
            tmp = Path(tmp)
            build_s = fresh_target = None
            if args.wheel is not None:
                if not args.wheel.is_file():
                    raise BenchError(f"--wheel {args.wheel}: no such file")
                wheel = args.wheel.resolve()
            else:
                out_dir = args.out_dir.resolve() if args.out_dir else tmp / "dist"
                out_dir.mkdir(parents=True, exist_ok=True)
                fresh_target = not args.target_dir.exists()
                print(f"building the wheel (cargo target {args.target_dir}) ...", flush=True)
                wheel, build_s = build_wheel(out_dir, target_dir=args.target_dir.resolve(),
                                             compatibility=args.compatibility)
                print(f"built {wheel.name} in {build_s:.1f} s", flush=True)
            facts = inspect_wheel(wheel)
            print(f"inspected: {facts['bytes'] / 1e6:.2f} MB, auditwheel {facts['auditwheel_tag']}, "
                  f"{len(facts['models'])} model files", flush=True)
            result = time_fresh_install(wheel, tmp / "install")
        problems = facts["problems"] + verify_problems(result, cargo_version())
        if result["total_s"] >= args.target:
            problems.append(f"end to end {result['total_s']:.1f} s, target {args.target:.0f} s")
    except BenchError as error:
        print(f"bench/wheel.py: {error}", file=sys.stderr)
        return 1
    markdown = report(facts, build_s, result, problems, args.target, fresh_target)
    print(markdown)
    if not args.no_write:
        raw = {"wheel": facts, "build_s": build_s, "build_fresh_target": fresh_target,
               "install": result, "target_s": args.target,
               "problems": problems, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
               "platform": platform.platform(), "python": platform.python_version(),
               "cpus": os.cpu_count()}
        _atomic_write(RESULTS / "wheel.md", markdown)
        _atomic_write(RESULTS / "wheel.json", json.dumps(raw, indent=2) + "\n")
        print(f"wrote {(RESULTS / 'wheel.md').relative_to(REPO)} and wheel.json")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
