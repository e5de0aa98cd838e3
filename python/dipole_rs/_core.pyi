"""Type stubs for the Rust extension (see rust/py/). Arrays are C-contiguous float64 unless
noted; the public, validating wrappers live in dipole_rs.pipeline and dipole_rs.field."""

from typing import Any, Optional, Tuple

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

class DipoleRsError(ValueError): ...

def estimate_normals(points: F64, k: int, method: str) -> F64: ...
def estimate_normals_auto(points: F64, k: int, method: str) -> tuple[F64, int]:
    """Normals and the k used; k = 0 picks it (auto_k) on the same kd-tree."""
def knn(points: F64, k: int) -> I64: ...
def stack_flips(
    points: F64, unit: F64, knn: I64, *, spacing: float, parallel: float, same_sheet: float, gap: float,
    reach: float, lateral: float, across_weight: float, broken_share: float, min_gain: float, per_round: int,
    max_rounds: int, min_broken: int, min_across: int, clean: bool,
) -> Tuple[F64, F64, F64, I64]:
    """Normals, agreement, relation weight and tree labels ((0,) where the rounds did not run)."""
def across_share(
    points: F64, unit: F64, knn: I64, *, spacing: float, parallel: float, same_sheet: float, gap: float,
    reach: float, lateral: float,
) -> float: ...
def sheet_normals(
    points: F64, knn: I64, *, band: float, reference: Optional[F64] = None, passes: int = 0, refit: bool = True,
) -> Tuple[F64, F64, F64]: ...
def own_sheet_smoothing(points: F64, normals: F64, knn: I64, *, band: float, parallel: float, passes: int) -> F64:
    """(n, 3) unit normals after `passes` of averaging over each point's own sheet."""
def wide_normals(points: F64, guide: I64, *, k: int, every: int = 1) -> F64:
    """(n, 3) unit PCA normals over each point's `k` nearest points (as `estimate_normals`
    with method "pca"), found by radius searches from the last column of `guide` (n, m) (a
    kNN table, each row the point itself first). With `every` > 1, fitted only at the points
    whose index is a multiple of it: each point takes the normal of the first such point in its
    row of `guide` (itself where there is none)."""
class PreparedCloud:
    """A cloud after `prepare`, kept on the Rust side: the stages run as its methods on its
    kNN graph and patches. Each attribute read returns a fresh numpy copy."""

    points: F64  # (n, 3) in the unit cube
    normals: F64  # (n, 3) unit, each patch oriented away from its centroid
    labels: I64  # (n,) patch ids 0 .. P-1
    planar: npt.NDArray[np.bool_]  # (P,)
    areas: F64  # (n,) per-point areas in the unit cube
    spacing: float  # mean point spacing in the unit cube
    centre: F64  # (3,) bounding-box centre
    extent: float  # bounding box's longest side
    k: int  # neighbours per point (k = 0 given to prepare picks it with auto_k)
    knn: npt.NDArray[np.uint32]  # (n, k), each row the point itself first
    def __len__(self) -> int: ...
    def take_searched(self) -> Optional[npt.NDArray[np.uint32]]:
        """The (n, search_k) rows of prepare's wider search (each the point itself first; `knn`
        is their first k columns), handed over once without a copy; None afterwards and when
        search_k <= k."""
    def with_normals(self, normals: F64, *, grid: int = 0, min_patch_size: int = 100, patch_size: int = 200) -> "PreparedCloud":
        """The same cloud with other unoriented normals, (n, 3) in input coordinates: the kNN
        graph, areas and spacing kept, the voxel patches and reference orientation redone (as
        `prepare(points, normals, k=self.k, ...)` without its search)."""
    def coherent_patches(self) -> F64:
        """The network-free coherent start (MST inside each non-planar patch): (n, 3)."""
    def probe_enclosure(self, normals: F64, confidence: Optional[F64] = None, *, softening: float, near_factor: float = 2.0) -> float:
        """Mean of min(|winding number|, 1) after the greedy loop alone, over an even sample
        of at most 20,000 points: about 1/2 for closed surfaces, near 0 for an open one. Its interactions
        are kept for a `propagate` with the same normals and confidence."""
    def propagate(
        self,
        normals: F64,
        confidence: Optional[F64] = None,
        prior: Optional[F64] = None,
        *,
        softening: float,
        near_factor: float = 2.0,
        diffusion_passes: int = 3,
        nesting_band: tuple[float, float] = (-0.25, 1.0),
        measure_agreement: bool = False,
    ) -> dict[str, Any]:
        """The module function `propagate` on this cloud's graph and patches (same keys);
        `softening` in unit-cube coordinates. Points a certain prior decides are not measured
        by `measure_agreement`: their field_cos and field_strength are 1."""

def prepare(
    points: F64,
    normals: Optional[F64] = None,
    *,
    k: int = 20,
    method: str = "jet",
    grid: int = 0,
    min_patch_size: int = 100,
    patch_size: int = 200,
    search_k: int = 0,
    noisy_k: int = 0,
    noisy_search_k: int = 0,
) -> PreparedCloud:
    """Normalise, kNN (k = 0 picks k with auto_k on the same kd-tree), normals, voxel patches
    and the reference orientation. `search_k` > k searches that many neighbours: the graph
    keeps the first k of each row, `PreparedCloud.take_searched` the whole rows. Where the
    graph's k is above `noisy_k`, `noisy_search_k` (when > 0) takes `search_k`'s place."""

def coherent_patches(points: F64, normals: F64, labels: I64, *, k: int = 20, knn: Optional[npt.NDArray[np.uint32]] = None) -> F64:
    """`knn`: the (n, k) graph `prepare` returned (built from `k` when not given)."""
def propagate(
    points: F64,
    normals: F64,
    labels: I64,
    areas: F64,
    confidence: Optional[F64] = None,
    prior: Optional[F64] = None,
    *,
    softening: float,
    k: int = 20,
    near_factor: float = 2.0,
    diffusion_passes: int = 3,
    nesting_band: tuple[float, float] = (-0.25, 1.0),
    measure_agreement: bool = False,
    knn: Optional[npt.NDArray[np.uint32]] = None,
) -> dict[str, Any]:
    """Keys: normals (n,3), patch_sign (P,) int8, order (P,) int64, diffusion_flips int, nesting_flips int,
    global_flip bool, mean_winding float, anchored_patches int, patches int; with
    `measure_agreement` also field_cos (n,), field_strength (n,), neighbour_agreement (n,).
    A point whose winding number (smoothed along its sheet) leaves `nesting_band` is flipped by
    the nesting pass. `prior` (n,) in [-1, 1]: evidence that each given normal's sign is right;
    patches with an area-weighted mean of at least 0.2 in magnitude are anchored (they seed the
    propagation and fix the global sign), points at 1 in magnitude keep the prior's sign."""

def auto_k(points: F64) -> int: ...
def winding_number(queries: F64, points: F64, normals: F64, areas: Optional[F64] = None, *, theta: float, softening: float) -> F64: ...
def dipole_field(queries: F64, points: F64, normals: F64, weights: F64, *, theta: float, softening: float) -> F64: ...
def representatives(points: F64, target: int) -> I64: ...
def distinct_rows(table: F64) -> tuple[I64, I64]:
    """(first, inverse) of the distinct rows of a C-contiguous (n, m) table, bit-exact
    (-0.0 equal to 0.0): first occurrences ascending; ``table[first][inverse]`` is `table`."""

def transfer_orientation(
    points: F64, normals: F64, rep_index: I64, rep_normals: F64, rep_confidence: Optional[F64] = None, *, k: int = 4
) -> tuple[F64, F64]:
    """Oriented normals (n,3) and per-point confidence (n,) from the k nearest representatives."""

def reference_evidence(
    points: F64, normals: F64, reference_points: F64, reference_normals: F64, *, k: int, max_distance: float
) -> F64:
    """(n,) evidence in [-1, 1] that each normal's sign agrees with the nearby reference normals."""
def side_evidence(
    points: F64,
    unit: F64,
    valid: npt.NDArray[np.bool_],
    knn: npt.NDArray[np.uint32],
    *,
    k: int,
    min_separation: float,
    min_gap: float,
    min_share: float,
    max_lateral: float,
    full_margin: float,
    min_voters: int,
    full_voters: int,
    loose_separation: float | None,
    max_kurtosis: float,
    min_support: float,
) -> F64:
    """(n,) thin-wall side evidence before `reliability` (`dipole_rs.thin.side_evidence` validates
    and scales it): points (n, 3) centred, unit (n, 3) unit normals, valid (n,) bool, knn (n, m)
    uint32 with m >= k, each row the point itself first."""
def grow_signs(points: F64, normals: F64, trusted: npt.NDArray[np.bool_], open: npt.NDArray[np.bool_], neighbours: I64, *,
               min_region: int, passes: int, share: float, parallel: float) -> Optional[npt.NDArray[np.bool_]]:
    """(n,) bool: the points the growth step of `thin.wall_faces` turns (signs by position from
    the `trusted` neighbours, for the `open` points), or None where it does not apply."""

def parallel_components(
    mask: npt.NDArray[np.bool_], neighbours: I64, unit: F64, *, parallel: float, minimum: int, signed: bool = False,
    points: Optional[F64] = None, max_normal_share: float = 1.0,
) -> I64:
    """(n,) labels 0.. of the `mask` pieces joined by neighbour edges with ``|n_i . n_j| >=
    parallel`` (`signed`: ``n_i . n_j >= parallel``), by smallest index; -1 outside `mask` and
    for pieces under `minimum` points. With `points`, an edge joins only where the offset
    ``x_j - x_i`` lies along ``n_i`` by at most `max_normal_share` of its length (in [0, 1])."""
def agreeing_jets(
    points: F64, normals: F64, k: int, *, agreement: float, degree: int, angle_scale: Optional[float], feet: bool,
    plane_test: Optional[float] = None,
) -> F64:
    """(n, 3): each point's jet (degree 2 or 3) over its `k` nearest neighbours whose unit
    `normals` have a cosine of at least `agreement` with its own (weighted by
    ``exp(-(angle / angle_scale)^2)`` when `angle_scale`, degrees, is given): its normal on the
    given one's side, or with `feet` the point moved onto the jet; unchanged without a fit.
    `plane_test` (degree 2): the plane's fit where the F statistic of the curvature terms is
    below it."""
def slope_rows(
    points: F64, unit: F64, neighbours: I64, *, spacing: float, smooth: float, parallel: float, sheet_gap: float,
) -> Tuple[npt.NDArray[np.bool_], F64]:
    """The winding slope's neighbour tests: (n,) bool, the points with a neighbour (after the
    first column, the point itself) whose normal has a cosine of at most `smooth` with theirs,
    and (n,) distances in spacings to the nearest neighbour off the tangent plane by more than
    `sheet_gap` with ``|cos| >= parallel`` (inf where none)."""
def two_sheet_share(
    points: F64, unit: F64, *, every: int, k: int, min_separation: float, min_gap: float, min_share: float,
    max_lateral: float,
) -> float:
    """Share of two-sheet neighbourhoods (the first pass of `side_evidence`) among every
    `every`-th point, their k nearest neighbours found among all points."""
