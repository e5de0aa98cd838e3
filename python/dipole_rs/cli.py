"""``dipole-rs-cli``: orient the normals of a point-cloud file.

    dipole-rs-cli INPUT [-o OUTPUT] [--overwrite] [--network | --no-network] [--k K]
                  [--normals {jet,pca,keep}] [--viewpoint X Y Z] [--up X Y Z] [--no-hints]
                  [--mesh MESH [--mesh-depth D] [--mesh-trim LEVELS]] [--preview PNG] [--threads N]
                  [--quiet]
    dipole-rs-cli INPUT... --out-dir DIR [--dask [ADDRESS]]   (tiles of one cloud, on Dask)
    dipole-rs-cli --version

Reads a PLY, XYZ, LAS/LAZ, PCD, E57, NPY or NPZ cloud, orients its normals with
`dipole_rs.orient` and writes ``<input stem>.oriented.<ext>`` beside the input in the input's
format (binary PLY for PLY and XYZ input) unless ``-o`` names another file, whose
extension picks the format; every original attribute (LAS: every dimension and the header) is
kept and the normals replaced. The file's own sensor context is used as a hint by default (PCD
VIEWPOINT and E57 scan poses as ``viewpoint``, ``up = +z`` for LAS/LAZ); ``--viewpoint`` and
``--up`` give hints, ``--no-hints`` ignores the file's. ``--mesh`` also writes a screened Poisson
surface of the oriented cloud (`dipole_rs.reconstruct`), ``--preview`` a PNG with several views
(`dipole_rs.render_preview`). Stage timings go to stderr. Exit status: 0 on success, 2 on any error
(one line on stderr), 130 when interrupted; no partial output file is ever left behind.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
import warnings
from pathlib import Path

PROG = "dipole-rs-cli"
_TAG = "[dipole-rs]"


#: Mesh formats `--mesh` writes (trimesh exporters) and the `--mesh-depth` range.
MESH_FORMATS = (".ply", ".obj", ".off", ".stl")
MESH_DEPTHS = (2, 14)


class CliError(Exception):
    """A user error the CLI reports as one line (exit status 2)."""


class _VersionAction(argparse.Action):
    """``--version``: the package and model versions, read only when asked for."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="print the package and model versions and exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        try:
            from dipole_rs._version import version_text
        except ImportError as error:  # a broken install: one line, not a traceback
            parser.exit(2, f"{PROG}: error: {_one_line(error)}\n")
        sys.stdout.write(version_text() + "\n")  # stdout, as argparse's own version action
        parser.exit(0)


def _parser():
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Orient point-cloud normals consistently outward (dipole propagation).",
    )
    parser.add_argument("input", metavar="INPUT", nargs="+",
                        help="point cloud: PLY, XYZ text (x y z [nx ny nz]), LAS/LAZ, PCD, E57, "
                             "PTX, PTS, NPY or NPZ (the content decides, then the extension); several "
                             "(tiles of one capture) with --out-dir")
    parser.add_argument("-o", "--output", metavar="OUTPUT",
                        help="output file (default: <input stem>.oriented.<ext> beside INPUT, "
                             "in INPUT's format; PLY for PLY/XYZ/PTX/PTS input); its extension "
                             "(.ply .xyz/.txt/.asc .las .laz .pcd .e57 .npy .npz) picks the format")
    parser.add_argument("--overwrite", action="store_true",
                        help="allow OUTPUT to be INPUT itself (replaced atomically)")
    network = parser.add_mutually_exclusive_group()
    network.add_argument("--network", action="store_true",
                         help="make patches coherent with the learned ensemble (the paper's "
                              "method; default)")
    network.add_argument("--no-network", action="store_true",
                         help="the network-free rule only (faster, no model)")
    parser.add_argument("--no-refine", action="store_true",
                        help="skip the winding-number refinement after propagation and the winding-slope test after the thin-wall stages")
    parser.add_argument("--no-thin-walls", action="store_true",
                        help="skip the thin-wall rule (faces of walls one or two spacings thick)")
    parser.add_argument("--keep-directions", action="store_true",
                        help="choose signs only: do not turn estimated normals that lie far off the winding "
                             "number's slope (the sides of thin parts) to its direction")
    parser.add_argument("--k", type=int, default=None, metavar="K",
                        help="neighbours for normals, patches and areas (default: library's)")
    parser.add_argument("--normals", choices=("jet", "pca", "keep"), default="jet",
                        help="estimate unoriented normals with jets (default) or PCA, or keep "
                             "the file's nx ny nz and orient those")
    parser.add_argument("--viewpoint", type=float, nargs=3, metavar=("X", "Y", "Z"),
                        help="sensor position the points were seen from (replaces the file's)")
    parser.add_argument("--up", type=float, nargs=3, metavar=("X", "Y", "Z"),
                        help="direction the captured surfaces face from far away (aerial: "
                             "0 0 1; replaces the file's)")
    parser.add_argument("--no-hints", action="store_true",
                        help="ignore the file's sensor context (PCD VIEWPOINT, E57 poses, "
                             "+z up for LAS/LAZ) and imply none from the cloud's geometry")
    parser.add_argument("--mesh", metavar="MESH",
                        help="also reconstruct a surface (screened Poisson, needs "
                             "dipole-rs[mesh]) and write it here (.ply, .obj, .off, .stl)")
    parser.add_argument("--mesh-depth", type=int, default=None, metavar="D",
                        help=f"Poisson octree depth for --mesh ({MESH_DEPTHS[0]}-{MESH_DEPTHS[1]}; "
                             "default: from the point count)")
    parser.add_argument("--mesh-trim", type=float, default=None, metavar="LEVELS",
                        help="for --mesh: trim the surface where Poisson's sample density is more than "
                             "LEVELS octree levels below its median (default 1.25: the unsupported shell "
                             "of an open scan; 0 keeps Poisson's whole closed surface)")
    parser.add_argument("--preview", metavar="PNG",
                        help="also write a picture of the oriented cloud from several views: from "
                             "its sensor and around it where a viewpoint or up oriented it, else along "
                             "its axes (needs dipole-rs[preview])")
    parser.add_argument("--reference", metavar="REF",
                        help="an oriented cloud (with normals; any readable format) to be "
                             "consistent with: where it covers INPUT its normals decide, the "
                             "rest follows by propagation")
    parser.add_argument("--confidence", action="store_true",
                        help="also write each point's confidence in its sign (0-1) as the "
                             "property orientation_confidence (PLY, LAS/LAZ, PCD, NPZ)")
    parser.add_argument("--min-confidence", type=float, default=None, metavar="C",
                        help="leave out of OUTPUT the points whose confidence in their sign is below C "
                             "(0-1; e.g. 0.9: those right 99.8%% of the time in the bench); an "
                             "organised PCD frame keeps its size (the points left out become NaN "
                             "pixels), LAS its header; --mesh and --preview still use every point")
    parser.add_argument("--out-dir", metavar="DIR",
                        help="orient all INPUTs as tiles of one cloud on Dask (needs "
                             "dipole-rs[dask]) and write one oriented file per input into DIR")
    parser.add_argument("--out-format", metavar="FMT",
                        help="with --out-dir: write every output as FMT (e57, laz, las, ply, pcd, xyz, npy, "
                             "npz), named <input stem>.<ext>, instead of in each input's format (PTX "
                             "and PTS inputs need it: they have no field for normals)")
    parser.add_argument("--dask", metavar="ADDRESS", nargs="?", const="local",
                        help="with --out-dir: the Dask scheduler to run on (default, or no "
                             "ADDRESS: a local cluster on this machine)")
    parser.add_argument("--json", metavar="REPORT",
                        help="write a JSON report: input, options, k, hints, stage timings, "
                             "counts, confidence summary, versions (with --out-dir: the tiles, their "
                             "signs and rules, hints, timings)")
    parser.add_argument("--threads", type=int, default=None, metavar="N",
                        help="worker threads (sets RAYON_NUM_THREADS)")
    parser.add_argument("--quiet", "-q", action="store_true", help="print nothing but errors")
    parser.add_argument("--version", action=_VersionAction)
    return parser


class Progress:
    """Stage timings on a stream: one line per stage; a live single-line bar on a terminal.

    Called as ``progress(stage, fraction)``; a stage starts at its first call and ends when
    its fraction reaches 1 or another stage starts. On a terminal, once the run has lasted
    `bar_after` seconds, a bar with the stage's fraction and elapsed time is redrawn with
    ``\\r`` at each call and, from a background thread, every `interval` seconds (so stages
    that report only their start and end still show time passing).

    Parameters
    ----------
    stream : file-like
        Where to print (stderr).
    enabled : bool, optional
        False prints nothing.
    bar_after : float, optional
        Seconds into the run before a terminal gets a bar.
    width : int, optional
        Bar width in characters.
    interval : float or None, optional
        Redraw period of the background thread; None draws only when called.
    clock : callable, optional
        Monotonic time in seconds.
    """

    def __init__(self, stream, enabled=True, *, bar_after=2.0, width=30, interval=0.25,
                 clock=time.perf_counter):
        self.stream = stream
        self.enabled = enabled
        self.bar_after = bar_after
        self.width = width
        self.interval = interval
        self.clock = clock
        try:
            self.tty = bool(stream.isatty())
        except (AttributeError, ValueError, OSError):
            self.tty = False
        self.start = clock()
        self.stage = None
        self.stage_start = None
        self.fraction = 0.0
        self.bar_len = 0
        self.last_draw = float("-inf")
        self.timings = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = None

    @property
    def live(self):
        """Whether a bar may be drawn (enabled, on a terminal)."""
        return self.enabled and self.tty

    def __call__(self, stage, fraction):
        try:
            fraction = min(max(float(fraction), 0.0), 1.0)
        except (TypeError, ValueError):
            fraction = 0.0
        with self._lock:
            now = self.clock()
            if stage != self.stage:
                self._finish(now)
                self.stage, self.stage_start = stage, now
            self.fraction = fraction
            if fraction >= 1.0:
                self._finish(now)
            elif self.live and now - self.start > self.bar_after and now - self.last_draw >= 0.1:
                self._draw(now)
        if self.live and self.interval and self._thread is None and not self._stop.is_set():
            self._thread = threading.Thread(target=self._tick, name="dipole-rs-progress",
                                            daemon=True)
            self._thread.start()

    def _tick(self):
        while not self._stop.wait(self.interval):
            with self._lock:
                now = self.clock()
                if self.stage is not None and now - self.start > self.bar_after:
                    try:
                        self._draw(now)
                    except (OSError, ValueError):  # stream closed under us
                        return

    def _draw(self, now):
        filled = int(round(self.fraction * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        text = (f"\r{_TAG} {self.stage:<16} [{bar}] {self.fraction * 100:3.0f}% "
                f"{now - self.stage_start:7.1f} s")
        self.stream.write(text + " " * max(self.bar_len - len(text), 0))
        self.stream.flush()
        self.bar_len = len(text)
        self.last_draw = now

    def _clear_bar(self):
        if self.bar_len:
            self.stream.write("\r" + " " * self.bar_len + "\r")
            self.bar_len = 0

    def _finish(self, now):
        if self.stage is None:
            return
        elapsed = now - self.stage_start
        self.timings.append((self.stage, elapsed))
        if self.enabled:
            self._clear_bar()
            self.stream.write(f"{_TAG} {self.stage:<16} {elapsed:7.2f} s\n")
            self.stream.flush()
        self.stage = None

    def _halt(self):
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=1.0)

    def close(self):
        """End the current stage (if any) and stop redrawing."""
        self._halt()
        with self._lock:
            self._finish(self.clock())

    def abort(self):
        """Drop the current stage and any bar (before printing an error)."""
        self._halt()
        with self._lock:
            if self.enabled:
                self._clear_bar()
                self.stream.flush()
            self.stage = None

    def message(self, text):
        """Print one line (unless disabled)."""
        with self._lock:
            if self.enabled:
                self._clear_bar()
                self.stream.write(f"{_TAG} {text}\n")
                self.stream.flush()


def _same_file(a, b):
    try:
        return os.path.samefile(a, b)
    except OSError:
        return Path(os.path.abspath(a)) == Path(os.path.abspath(b))


def _one_line(error):
    if isinstance(error, OSError) and error.strerror:
        text = error.strerror
        if error.filename is not None:
            text += f": {os.fsdecode(error.filename)}"
        if getattr(error, "filename2", None) is not None:
            text += f" -> {os.fsdecode(error.filename2)}"
    else:
        text = str(error) or type(error).__name__
    return " ".join(text.split())


def main(argv=None):
    """Run the CLI.

    Parameters
    ----------
    argv : list of str, optional
        Arguments without the program name (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        0 on success, 2 on error, 130 when interrupted.
    """
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exit_:  # --help, or a usage error argparse already reported
        return exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 2)
    if args.threads is not None:
        if args.threads < 1:
            print(f"{PROG}: error: --threads must be at least 1, got {args.threads}",
                  file=sys.stderr)
            return 2
        # Must happen before the Rust thread pool first starts (it starts lazily).
        os.environ["RAYON_NUM_THREADS"] = str(args.threads)
    progress = Progress(sys.stderr, enabled=not args.quiet)
    try:
        if args.out_dir is not None or args.dask is not None or len(args.input) > 1:
            from dipole_rs.distributed import run_cli

            return run_cli(args, progress, CliError)
        args.input = args.input[0]
        return _run(args, progress)
    except KeyboardInterrupt:
        progress.abort()
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except (CliError, ValueError, TypeError, OSError, RuntimeError, ImportError,
            MemoryError) as error:
        progress.abort()
        print(f"{PROG}: error: {_one_line(error)}", file=sys.stderr)
        return 2
    finally:
        progress._halt()  # no redrawing thread survives main, whatever happened


def _default_output(source):
    """``<stem>.oriented.<ext>`` beside `source`, in the format its content has.

    PLY and XYZ input gives binary PLY, as before formats grew; so do PTX and PTS, which have
    no field for normals.
    """
    from dipole_rs.io import FORMATS, READ_ONLY_FORMATS, detect_format

    found = detect_format(source)
    if found in ("ply", "xyz", *READ_ONLY_FORMATS):
        suffix = ".ply"
    elif found == "las" and source.suffix.lower() in (".las", ".laz"):
        suffix = source.suffix
    elif source.suffix.lower() in FORMATS[found]:
        suffix = source.suffix
    else:
        suffix = FORMATS[found][0]
    return source.with_name(source.stem + ".oriented" + suffix)


def _vector_text(values):
    return "(" + ", ".join(f"{float(v):.6g}" for v in values) + ")"


def _hints(args, cloud):
    """The viewpoint/up keyword arguments for `orient` and a line saying where they came from."""
    import numpy as np

    kwargs, said, from_file = {}, [], False
    if args.viewpoint is not None:
        kwargs["viewpoint"] = np.array(args.viewpoint, dtype=np.float64)
        said.append(f"viewpoint {_vector_text(args.viewpoint)} from --viewpoint")
    elif not args.no_hints and cloud.viewpoints is not None:
        kwargs["viewpoint"], from_file = cloud.viewpoints, True
        scans = len(np.unique(cloud.viewpoints, axis=0))
        said.append(f"per-point viewpoints from the file's {scans} scan origins")
    elif not args.no_hints and cloud.viewpoint is not None:
        kwargs["viewpoint"], from_file = cloud.viewpoint, True
        origin = "VIEWPOINT" if cloud.format.startswith("pcd") else "scan origin"
        said.append(f"viewpoint {_vector_text(cloud.viewpoint)} from the file's {origin}")
    if args.up is not None:
        if not np.any(args.up):
            raise CliError("--up must not be the zero vector")
        kwargs["up"] = np.array(args.up, dtype=np.float64)
        said.append(f"up {_vector_text(args.up)} from --up")
    elif not args.no_hints and cloud.up is not None:
        kwargs["up"], from_file = cloud.up, True
        said.append(f"up {_vector_text(cloud.up)} for {cloud.format.upper()} (aerial data is "
                    "seen from above)")
    if "viewpoint" not in kwargs and not args.no_hints:
        trajectory = _scanline_viewpoints(cloud)
        if trajectory is not None:
            kwargs["viewpoint"], lines, from_file = trajectory[0], trajectory[1], True
            said.append(f"per-point sensor positions from the scan records of {lines} flight "
                        "line(s)")
    if not all(np.all(np.isfinite(v)) for v in kwargs.values()):
        raise CliError("--viewpoint and --up must be finite numbers")
    if args.no_hints:
        kwargs["implied_hints"] = False  # nor one the geometry would imply
    if said:
        line = "hint: " + "; ".join(said)
        if from_file:
            line += " (--no-hints ignores the file's)"
    elif args.no_hints:
        line = "hint: none (--no-hints)"
    else:
        line = None
    return kwargs, line


#: LAS dimensions that give the aircraft's position at each pulse (laspy's names).
_SCAN_ANGLES = ("scan_angle", "scan_angle_rank")


def _scanline_viewpoints(cloud):
    """Per-point sensor positions from airborne LAS scan records, and the number of flight
    lines; None when the records are missing or do not give a trajectory."""
    import numpy as np

    from dipole_rs.sensor import viewpoints_from_scanlines

    props = cloud.properties
    angle = next((props[name] for name in _SCAN_ANGLES if name in props), None)
    if angle is None or "gps_time" not in props or "scan_direction_flag" not in props:
        return None
    strips = props.get("point_source_id", np.zeros(len(cloud.points), dtype=np.int64))
    viewpoints = np.empty_like(cloud.points)
    ids = np.unique(strips)
    try:
        for strip in ids:
            rows = np.flatnonzero(strips == strip)
            viewpoints[rows] = viewpoints_from_scanlines(
                cloud.points[rows], props["gps_time"][rows], angle[rows], props["scan_direction_flag"][rows])
    except ValueError:  # too few sweeps, constant angles...: no trajectory, `up` still holds
        return None
    if not np.all(np.isfinite(viewpoints)):
        return None
    return viewpoints, len(ids)


def _run(args, progress):

    import dipole_rs
    from dipole_rs.io import check_output, read_point_cloud

    source = Path(args.input)
    if not source.exists():
        raise CliError(f"input file not found: {source}")
    if source.is_dir():
        raise CliError(f"input is a directory: {source}")
    target = Path(args.output) if args.output else _default_output(source)
    if _same_file(source, target) and not args.overwrite:
        raise CliError(f"output {target} is the input file; pass --overwrite to replace it")
    if args.out_format is not None:
        raise CliError("--out-format is for --out-dir (tiled orientation); name the output with -o")
    _check_writable_format(target, "output")
    _check_output_extension(target)
    if not target.parent.is_dir():  # fail now rather than after a long orientation
        raise CliError(f"output directory does not exist: {target.parent}")
    if args.k is not None and args.k < 3:
        raise CliError(f"--k must be at least 3, got {args.k}")
    _check_min_confidence(args, CliError)
    _check_confidence_output(args, [target])
    _check_extras(args, source, target)
    if args.json is not None and not Path(args.json).parent.is_dir():
        raise CliError(f"--json directory does not exist: {Path(args.json).parent}")
    if args.reference is not None and not Path(args.reference).is_file():
        raise CliError(f"--reference file not found: {args.reference}")

    progress("read", 0.0)
    cloud = read_point_cloud(source)
    progress("read", 1.0)
    n = len(cloud.points)
    if n == 0:
        raise CliError(f"{source} contains no points")
    try:  # the file's attributes must fit the output's format, before the orientation
        check_output(target, cloud.properties, like=cloud)
    except (ValueError, TypeError) as error:
        raise CliError(f"{target}: {error}") from None

    normals = None
    kwargs = {"network": not args.no_network, "refine": not args.no_refine, "thin_walls": not args.no_thin_walls,
              "turn_normals": not args.keep_directions, "progress": progress}
    if args.normals == "keep":
        normals = cloud.normals
        if normals is None:
            raise CliError(f"--normals keep: {source} has no "
                           f"{', '.join(cloud.normal_names)} properties")
    else:
        kwargs["method"] = args.normals
    if args.k is not None:
        kwargs["k"] = args.k
    hints, hint_line = _hints(args, cloud)
    kwargs.update(hints)
    if hint_line:
        progress.message(hint_line)
    if args.reference is not None:
        reference = read_point_cloud(Path(args.reference))
        if reference.normals is None:
            raise CliError(f"--reference {args.reference} has no normals "
                           f"({', '.join(reference.normal_names)})")
        kwargs["reference"] = (reference.points, reference.normals)
        progress.message(f"reference: {len(reference.points)} oriented points from {args.reference}")
    kwargs["confidence"] = (args.confidence or args.json is not None or args.preview is not None
                            or args.min_confidence is not None)
    try:
        with warnings.catch_warnings():  # an ignored hint is reported below, in one line
            warnings.simplefilter("ignore", UserWarning)
            result = dipole_rs.orient_detailed(cloud.points, normals, **kwargs)
        oriented = result.normals
    except dipole_rs.DipoleRsError as error:
        from dipole_rs.pipeline import LINE_ADVICE

        if LINE_ADVICE not in str(error):
            raise
        raise CliError(str(error).replace(LINE_ADVICE, "give the file's normals and pass --normals keep to choose "
                                          "only their signs")) from None
    except FileNotFoundError as error:
        if kwargs["network"]:
            raise CliError(f"{_one_line(error)} (the network ensemble is missing; pass "
                           "--no-network to orient without it)") from error
        raise
    for name, reason in result.stats.get("ignored_hints", {}).items():
        progress.message(f"hint ignored: {name}: {reason}")
    for name, value in result.stats.get("implied_hint", {}).items():
        # What the geometry implied (a frame or a scan in its sensor's coordinates, a height
        # field): said, so that a wrong guess can be overruled with --viewpoint or --up.
        progress.message(f"hint implied by the cloud's geometry: {name} ({', '.join(f'{v:g}' for v in value)}); "
                         "--viewpoint or --up overrule it")
    _report_artefacts(progress, result.stats)
    keep = None
    if args.min_confidence is not None:
        keep = result.confidence >= args.min_confidence
        if not keep.any():
            raise CliError(f"--min-confidence {args.min_confidence:g} leaves no point (the highest "
                           f"confidence is {float(result.confidence.max()):.3f}); nothing was written")
    progress("write", 0.0)
    written = write_oriented(target, cloud, oriented, confidence=result.confidence, keep=keep,
                             confidence_property=CONFIDENCE_PROPERTY if args.confidence else None,
                             stale=(CONFIDENCE_PROPERTY,))
    progress("write", 1.0)
    extras = _write_extras(args, cloud.points, oriented, progress, confidence=result.confidence,
                           hints=_hints_used(kwargs, result.stats), vertical=_scanner_vertical(cloud))
    progress.close()
    if args.json is not None:
        _write_report(Path(args.json), args, source, target, cloud, result, progress, extras,
                      points_written=len(written.points))
    left_out = "" if written is cloud else (f" of {n} ({n - len(written.points)} below confidence "
                                            f"{args.min_confidence:g} left out)")
    progress.message(f"wrote {len(written.points)} points{left_out} to {target} "
                     f"({progress.clock() - progress.start:.2f} s)")
    return 0


#: The per-point property the CLI writes the confidence to (PLY/LAS/PCD/NPZ).
CONFIDENCE_PROPERTY = "orientation_confidence"


def _report_artefacts(progress, stats):
    """Says how many rows were copies of others and how many points lay far from the rest
    (`dipole_rs.artefacts`): both change what a point's normal was decided from."""
    copies, far = stats.get("duplicate_points", 0), stats.get("far_points", 0)
    if copies:
        progress.message(f"{copies:,} {'point is an exact copy' if copies == 1 else 'points are exact copies'} "
                         "of others: each oriented with its original")
    if far:
        progress.message(f"{far:,} {'point lies' if far == 1 else 'points lie'} far from the rest of the cloud: "
                         "oriented on their own")


def write_oriented(target, cloud, normals, *, confidence=None, confidence_property=None, keep=None, stale=()):
    """Write `cloud` to `target` (`like=` itself, so its format's context is kept) with
    `normals`: its own normal columns and the `stale` properties dropped, `confidence` as the
    property `confidence_property` where that is given, and only the `keep` points (a mask)
    where that is given (`PointCloud.select`). Returns the cloud written."""
    import numpy as np

    from dipole_rs.io import write_point_cloud

    coord_dtype = np.float32 if cloud.coord_dtype == np.float32 else np.float64
    if keep is not None:
        cloud, normals = cloud.select(keep), normals[keep]
        confidence = None if confidence is None else confidence[keep]
    dropped = {"nx", "ny", "nz", *cloud.normal_names, *stale}
    properties = {name: values for name, values in cloud.properties.items() if name not in dropped}
    if confidence_property:
        properties[confidence_property] = confidence
    write_point_cloud(target, cloud.points, normals, properties, coord_dtype=coord_dtype, like=cloud)
    return cloud


def _confidence_summary(confidence):
    import numpy as np

    if confidence is None or len(confidence) == 0:
        return None
    c = np.asarray(confidence, dtype=np.float64)
    quantiles = np.quantile(c, [0.05, 0.25, 0.5, 0.75, 0.95])
    return {
        "mean": float(c.mean()),
        "min": float(c.min()),
        "quantiles": dict(zip(("p05", "p25", "p50", "p75", "p95"), map(float, quantiles))),
        "share_at_least_0.9": float(np.mean(c >= 0.9)),
        "share_below_0.5": float(np.mean(c < 0.5)),
    }


def _write_report(path, args, source, target, cloud, result, progress, extras=None, points_written=None):
    """The --json report, written atomically; `extras`: what `_write_extras` wrote."""
    import json

    import dipole_rs
    from dipole_rs._version import model_version
    from dipole_rs.io import _atomic_write

    report = {
        "version": dipole_rs.__version__,
        "model_version": model_version(),
        "input": {"path": str(source), "format": cloud.format, "points": len(cloud.points)},
        "output": {"path": str(target), "mesh": args.mesh, "preview": args.preview,
                   "confidence_property": CONFIDENCE_PROPERTY if args.confidence else None,
                   "min_confidence": args.min_confidence, "points": points_written},
        "options": {"network": not args.no_network, "refine": not args.no_refine, "thin_walls": not args.no_thin_walls,
                    "turn_normals": not args.keep_directions, "k": args.k, "normals": args.normals,
                    "threads": args.threads, "reference": args.reference,
                    "no_hints": args.no_hints},
        "k": result.k,
        "hints": result.hints,
        "counts": result.stats,
        "timings": {"stages": dict(result.timings),
                    "cli": {name: seconds for name, seconds in progress.timings},
                    "total": progress.clock() - progress.start},
        "confidence": _confidence_summary(result.confidence),
        **(extras or {}),
    }
    text = json.dumps(report, indent=2, default=float) + "\n"
    _atomic_write(path, lambda f: f.write(text.encode()))
    progress.message(f"wrote a report to {path}")


def _check_output_extension(target):
    """-o must name a format by its extension: `write_point_cloud` writes PLY for any other,
    which a mistyped name (``scan.lsa``) would get silently."""
    from dipole_rs.io import FORMATS, READ_ONLY_FORMATS

    written = [ext for name, exts in FORMATS.items() if name not in READ_ONLY_FORMATS for ext in exts]
    if target.suffix.lower() not in written:
        found = f"extension {target.suffix!r}" if target.suffix else "no extension"
        raise CliError(f"output {target} has {found}, which names no format: end it in {', '.join(written)}")


def _check_writable_format(target, what, error=None,
                           remedy="name an .e57 (scans and positions kept), .ply, .las/.laz or .pcd file"):
    """Fail before any work when `target`'s format is read only (PTX, PTS)."""
    from dipole_rs.io import READ_ONLY_FORMATS, output_format

    found = output_format(target)
    if found in READ_ONLY_FORMATS:
        raise (error or CliError)(f"{what} {target} would be {found.upper()}, which is read only (no field for "
                                  f"normals): {remedy}")


def _check_min_confidence(args, error):
    """--min-confidence must be a number in [0, 1]."""
    value = args.min_confidence
    if value is not None and not 0.0 <= value <= 1.0:  # NaN fails too
        raise error(f"--min-confidence must be in 0-1, got {value:g}")


def _check_confidence_output(args, targets):
    """With --confidence, fail before any work when an output's format has nowhere to put it."""
    from dipole_rs.io import NO_PROPERTY_FORMATS, output_format

    if not args.confidence:
        return
    for target in targets:
        found = output_format(target)
        if found in NO_PROPERTY_FORMATS:
            raise CliError(f"--confidence: {target} would be {found.upper()}, which has no per-point property "
                           "to hold it; write PLY, LAS/LAZ, PCD or NPZ")


def _check_extras(args, source, target):
    """Fail before any work when --mesh/--preview cannot be written or their extra is missing."""
    for flag, value, suffixes in (("--mesh", args.mesh, MESH_FORMATS), ("--preview", args.preview, (".png",))):
        if value is None:
            continue
        path = Path(value)
        if path.suffix.lower() not in suffixes:
            raise CliError(f"{flag} {path}: the name must end in {', '.join(suffixes)}")
        if not path.parent.is_dir():
            raise CliError(f"{flag} directory does not exist: {path.parent}")
        if _same_file(path, source) or _same_file(path, target):
            raise CliError(f"{flag} {path} is the input or the output file")
    if args.mesh_trim is not None:
        if args.mesh is None:
            raise CliError("--mesh-trim needs --mesh")
        if not 0 <= args.mesh_trim < float("inf"):  # NaN fails too
            raise CliError(f"--mesh-trim must be a number of levels >= 0, got {args.mesh_trim:g}")
    if args.mesh_depth is not None:
        if args.mesh is None:
            raise CliError("--mesh-depth needs --mesh")
        if not MESH_DEPTHS[0] <= args.mesh_depth <= MESH_DEPTHS[1]:
            raise CliError(f"--mesh-depth must be in {MESH_DEPTHS[0]}-{MESH_DEPTHS[1]}, got {args.mesh_depth}")
    if args.mesh is not None:
        from dipole_rs.reconstruct import _pymeshlab

        _pymeshlab()
    if args.preview is not None:
        from dipole_rs.preview import _matplotlib

        _matplotlib()


def _hints_used(kwargs, stats):
    """The viewpoint and up that oriented the cloud: given (or from the file) or implied by its
    geometry, less those `orient` ignored (`stats`: `Orientation.stats`)."""
    used = {name: kwargs[name] for name in ("viewpoint", "up") if kwargs.get(name) is not None}
    used.update(stats.get("implied_hint", {}))
    for name in stats.get("ignored_hints", {}):
        used.pop(name, None)
    return used


def _scanner_vertical(cloud):
    """The z axis of the scanner that captured a one-scan PTX or E57 file, in the cloud's frame
    (the panorama's up), or None."""
    import numpy as np

    scans = cloud.meta.get("ptx", {}).get("scans")
    if scans and len(scans) == 1:
        return np.asarray(scans[0]["transform"][2, :3], dtype=np.float64)  # [0 0 1 0] @ transform
    scans = cloud.meta.get("e57", {}).get("scans")
    if scans and len(scans) == 1:
        from dipole_rs.io.e57 import _rotation_matrix

        return _rotation_matrix(scans[0]["rotation"])[:, 2]
    return None


def _write_preview(path, points, normals, confidence, hints, progress, title=None, vertical=None):
    """The --preview picture (written atomically): from the sensor where a viewpoint oriented
    the cloud (cut at it where it is one position), from above where an up did, else the
    default views (`hints`: `_hints_used`). Returns what the --json report says of it."""
    import numpy as np

    from dipole_rs.preview import _one_position, render_preview, sensor_views

    options = {} if title is None else {"title": title}
    if "viewpoint" in hints:
        viewpoint = _one_position(np.asarray(hints["viewpoint"], dtype=np.float64))
        options["views"] = sensor_views(points, normals, viewpoint=viewpoint,
                                        vertical=vertical if viewpoint.ndim == 1 else None)
        if viewpoint.ndim == 1:
            options["viewpoint"] = viewpoint
            if vertical is not None:
                options["vertical"] = vertical
    else:
        options["views"] = sensor_views(points, normals, up=hints.get("up"))
    progress("preview", 0.0)
    info = render_preview(points, normals, path, confidence=confidence, **options)
    progress("preview", 1.0)
    progress.message(f"wrote a preview to {path}")
    cut = options.get("viewpoint")
    return {"path": str(info.path), "views": [label for label, _ in info.panels],
            "cut_at": None if cut is None else [float(v) for v in cut],
            "drawn": info.drawn, "low_confidence": info.low_confidence}


#: `reconstruct`'s mesh metadata that the --json report repeats.
MESH_REPORT = ("poisson_depth", "poisson_point_weight", "poisson_trim", "refit_k", "refit_degree", "refit_agreement",
               "denoise_k", "poisson_pieces", "poisson_piece_depths", "poisson_pieces_without_surface")


def _write_extras(args, points, normals, progress, confidence=None, hints=None, vertical=None):
    """The --mesh and --preview outputs of an oriented cloud (each written atomically);
    `hints`: the viewpoint and up that oriented it (`_hints_used`). Returns what the --json
    report says of them: ``{"mesh": {...}, "preview": {...}}`` for those written."""
    written = {}
    if args.mesh is not None:
        import dipole_rs
        from dipole_rs.io import _atomic_write
        from dipole_rs.reconstruct import DEFAULT_TRIM, TRIM_ADVICE

        progress("mesh", 0.0)
        # Estimated normals are refitted over their agreeing neighbours for the surface (signs
        # kept); a file's own normals (--normals keep) are used as they are.
        trim = DEFAULT_TRIM if args.mesh_trim is None else args.mesh_trim
        try:
            mesh = dipole_rs.reconstruct(points, normals, depth=args.mesh_depth, threads=args.threads, trim=trim,
                                         refit_normals=args.normals != "keep")
        except dipole_rs.DipoleRsError as exc:
            # In the CLI's own terms (reconstruct's message names its `trim` argument); the
            # oriented cloud is written already.
            reason = str(exc).replace(TRIM_ADVICE, "lower --mesh-trim or pass --mesh-trim 0")
            raise CliError(f"--mesh {args.mesh}: {reason} (the oriented cloud was written)") from None
        path = Path(args.mesh)
        _atomic_write(path, lambda f: mesh.export(file_obj=f, file_type=path.suffix.lower()[1:]))
        progress("mesh", 1.0)
        pieces = mesh.metadata["poisson_pieces"]
        apart = "" if pieces == 1 else f"; {pieces} pieces apart, each in its own octree"
        progress.message(f"wrote a mesh of {len(mesh.faces)} faces (Poisson depth "
                         f"{mesh.metadata['poisson_depth']}{apart}) to {path}")
        for failure in mesh.metadata["poisson_pieces_without_surface"]:
            progress.message(f"mesh: a piece of {failure} (left out)")
        written["mesh"] = {"path": str(path), "vertices": len(mesh.vertices), "faces": len(mesh.faces),
                           **{name: mesh.metadata.get(name) for name in MESH_REPORT}}
    if args.preview is not None:
        written["preview"] = _write_preview(Path(args.preview), points, normals, confidence, hints or {}, progress,
                                            vertical=vertical)
    return written


if __name__ == "__main__":
    sys.exit(main())
