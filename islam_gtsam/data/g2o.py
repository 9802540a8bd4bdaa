"""Reading 3D g2o pose graphs (VERTEX_SE3:QUAT / EDGE_SE3:QUAT) into numpy, and into a pose-only graph.

Line formats (g2o):
    VERTEX_SE3:QUAT id x y z qx qy qz qw
    EDGE_SE3:QUAT i j x y z qx qy qz qw  I11 I12 ... I16 I22 ... I66   (upper triangle, row-major)
The information matrix is in g2o's tangent order [t, r] (translation first); gtsam's Pose3 is
[r, t], so it is permuted here: I_gtsam = P I_g2o P^T with P swapping the two 3-blocks. As
`gtsam.readG2o` does, the rotation block is taken as the information of gtsam's rotation
tangent (g2o's own error uses the quaternion's vector part; the files are used as published).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import make_se3, quat_xyzw_to_rotmat

if TYPE_CHECKING:  # gtsam is imported where graphs are built, so reading stays numpy-only
    import gtsam

log = logging.getLogger(__name__)

# g2o [t, r] <-> gtsam [r, t]: the same swap in both directions.
G2O_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])


@dataclass
class PoseGraph3D:
    """A 3D pose graph.

    Attributes:
        vertex_ids: [N] int, the file's vertex ids (sorted).
        T_world_vertex: [N, 4, 4] initial poses, in vertex_ids order.
        edge_i, edge_j: [E] int, positions (not ids) into vertex_ids.
        T_i_j: [E, 4, 4] relative-pose measurements.
        information: [E, 6, 6] information matrices in gtsam order [r, t].
        name: file stem.
    """

    vertex_ids: np.ndarray
    T_world_vertex: np.ndarray
    edge_i: np.ndarray
    edge_j: np.ndarray
    T_i_j: np.ndarray
    information: np.ndarray
    name: str = ""

    @property
    def num_vertices(self) -> int:
        return int(self.vertex_ids.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self.edge_i.shape[0])


def information_g2o_to_gtsam(info_g2o: np.ndarray) -> np.ndarray:
    """[..., 6, 6] information in g2o order [t, r] -> gtsam order [r, t]."""
    info = np.asarray(info_g2o, dtype=np.float64)
    return info[..., G2O_TO_GTSAM, :][..., :, G2O_TO_GTSAM]


def _upper_to_full(values: np.ndarray) -> np.ndarray:
    """21 upper-triangular entries (row-major) -> symmetric [6, 6]."""
    M = np.zeros((6, 6))
    M[np.triu_indices(6)] = values
    return M + np.triu(M, 1).T


def read_g2o_3d(path: str | Path) -> PoseGraph3D:
    """Parse a 3D g2o file; IslamError naming file and line for anything malformed.

    Lines of other types (FIX, comments, 2D tags) are skipped with one log message per tag,
    except 2D vertices/edges, which make the file a 2D graph: an error.
    """
    path = Path(path)
    if not path.is_file():
        raise IslamError(f"pose graph {path} does not exist")
    ids, poses, edges, meas, infos = _read_g2o_3d_lines(path)
    if not ids:
        raise IslamError(f"{path}: no VERTEX_SE3:QUAT lines; is it a 3D g2o pose graph?")
    poses_a, meas_a = np.asarray(poses), np.asarray(meas).reshape(-1, 7)
    table = np.concatenate([poses_a, meas_a]) if len(meas) else poses_a
    if not np.all(np.isfinite(table)) or (infos and not np.all(np.isfinite(infos))):
        raise IslamError(f"{path}: contains NaN or infinite numbers")
    order = np.argsort(ids)
    vertex_ids = np.asarray(ids, dtype=np.int64)[order]
    if np.any(np.diff(vertex_ids) == 0):
        raise IslamError(f"{path}: duplicate vertex ids")
    position = {int(v): n for n, v in enumerate(vertex_ids)}
    try:
        ei = np.array([position[i] for i, _ in edges], dtype=np.int64)
        ej = np.array([position[j] for _, j in edges], dtype=np.int64)
    except KeyError as exc:
        raise IslamError(f"{path}: an edge refers to vertex {exc.args[0]}, which the file does not define") from None
    T_world = make_se3(quat_xyzw_to_rotmat(poses_a[order, 3:7]), poses_a[order, :3])
    T_ij = make_se3(quat_xyzw_to_rotmat(meas_a[:, 3:7]), meas_a[:, :3]) if len(meas) else np.zeros((0, 4, 4))
    info = (
        information_g2o_to_gtsam(np.stack([_upper_to_full(np.asarray(x)) for x in infos]))
        if infos
        else np.zeros((0, 6, 6))
    )
    return PoseGraph3D(vertex_ids, T_world, ei, ej, T_ij, info, name=path.stem)


def _read_g2o_3d_lines(path: Path) -> tuple[list, list, list, list, list]:
    """(vertex ids, vertex [x y z qx qy qz qw], edges (i, j), edge [x y z qx qy qz qw], edge information
    upper triangles [21]) as the lines of the file give them; other tags skipped (2D ones refused)."""
    ids: list[int] = []
    poses: list[list[float]] = []
    edges: list[tuple[int, int]] = []
    meas: list[list[float]] = []
    infos: list[list[float]] = []
    skipped: dict[str, int] = {}
    with path.open() as handle:
        for line_no, line in enumerate(handle, 1):
            parts = line.split()
            if not parts or parts[0].startswith("#"):
                continue
            tag = parts[0]
            try:
                if tag == "VERTEX_SE3:QUAT":
                    if len(parts) < 9:
                        raise ValueError("needs id x y z qx qy qz qw")
                    ids.append(int(parts[1]))
                    poses.append([float(x) for x in parts[2:9]])
                elif tag == "EDGE_SE3:QUAT":
                    if len(parts) < 31:
                        raise ValueError("needs i j x y z qx qy qz qw and 21 information entries")
                    edges.append((int(parts[1]), int(parts[2])))
                    meas.append([float(x) for x in parts[3:10]])
                    infos.append([float(x) for x in parts[10:31]])
                elif tag in ("VERTEX_SE2", "EDGE_SE2"):
                    raise IslamError(f"{path} line {line_no}: a 2D g2o graph ({tag}); only 3D graphs are read")
                else:
                    skipped[tag] = skipped.get(tag, 0) + 1
            except ValueError as exc:
                raise IslamError(f"{path} line {line_no}: malformed {tag} line ({exc})") from None
    for tag, count in skipped.items():
        log.info("%s: skipped %d '%s' lines", path.name, count, tag)
    return ids, poses, edges, meas, infos


def non_positive_definite_edges(graph: PoseGraph3D) -> np.ndarray:
    """Edges whose information is not symmetric positive definite, [K] int.

    Some published files have them (cubicle.g2o: 5021 of 16869 edges as distributed);
    gtsam.readG2o does not complain, its Cholesky silently builds a different PD model.
    """
    if graph.num_edges == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.linalg.eigvalsh(graph.information).min(axis=1) <= 0.0)


def pose_graph_factors(
    graph: PoseGraph3D, prior_sigmas: np.ndarray | None = None
) -> "tuple[gtsam.NonlinearFactorGraph, gtsam.Values]":
    """Our C_VO / loop factors (factors.pvgo.vo_factor, Gaussian noise from each edge's
    information) plus a prior on the first vertex (the gauge): (NonlinearFactorGraph, Values).

    Keys are X(position in vertex_ids). `prior_sigmas` [6] in gtsam order (default 1e-6 rad / m
    so the prior fixes the gauge without adding measurable cost). An edge whose information is
    not positive definite is an IslamError naming it (see non_positive_definite_edges).
    """
    import gtsam  # lazy, as the module's TYPE_CHECKING note says: reading a .g2o file stays numpy-only

    from factors import noise, pvgo
    from factors.pvgo import X

    nfg = gtsam.NonlinearFactorGraph()
    for e in range(graph.num_edges):
        what = f"edge {e} ({graph.vertex_ids[graph.edge_i[e]]}-{graph.vertex_ids[graph.edge_j[e]]}) factor loop"
        cov = np.linalg.inv(noise.check_covariance(graph.information[e], what))
        nfg.add(
            pvgo.vo_factor(
                int(graph.edge_i[e]), int(graph.edge_j[e]), graph.T_i_j[e], noise.gaussian(0.5 * (cov + cov.T), what)
            )
        )
    sig = np.full(6, 1e-6) if prior_sigmas is None else np.asarray(prior_sigmas, float)
    T0 = graph.T_world_vertex[0]
    nfg.add(
        gtsam.PriorFactorPose3(
            X(0), gtsam.Pose3(gtsam.Rot3(T0[:3, :3]), T0[:3, 3].copy()), gtsam.noiseModel.Diagonal.Sigmas(sig)
        )
    )
    values = gtsam.Values()
    for n, T in enumerate(graph.T_world_vertex):
        values.insert(X(n), gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3].copy()))
    return nfg, values


def pose_graph_from_gtsam(
    nfg: "gtsam.NonlinearFactorGraph", values: "gtsam.Values | None" = None, name: str = ""
) -> PoseGraph3D:
    """A PoseGraph3D from a graph of BetweenFactorPose3 (e.g. gtsam.readG2o of a TORO EDGE3 file).

    Information comes from each factor's noise model (gtsam order). Where `values` lacks poses
    (TORO files have no vertices), the initial poses chain the edges from the first key at the
    identity, in file order, as the edge list's spanning tree.
    """
    # pybind hands back each factor as its own class (BetweenFactorPose3); the stubs say NonlinearFactor
    edges = [cast("gtsam.BetweenFactorPose3", nfg.at(n)) for n in range(nfg.size())]
    keys = sorted({int(k) for f in edges for k in f.keys()})
    if not edges or not keys:
        raise IslamError(f"pose graph {name or ''} has no BetweenFactorPose3 edges")
    position = {k: n for n, k in enumerate(keys)}
    ei = np.array([position[int(f.keys()[0])] for f in edges], dtype=np.int64)
    ej = np.array([position[int(f.keys()[1])] for f in edges], dtype=np.int64)
    T_ij = np.stack([f.measured().matrix() for f in edges])
    info = np.stack([cast("gtsam.noiseModel.Gaussian", f.noiseModel()).information() for f in edges])
    T = np.full((len(keys), 4, 4), np.nan)
    if values is not None and all(values.exists(k) for k in keys):
        T = np.stack([values.atPose3(k).matrix() for k in keys])
    else:
        T[0] = np.eye(4)
        known = np.zeros(len(keys), dtype=bool)
        known[0] = True
        changed = True
        while changed and not known.all():  # chain along edges until every pose is reached
            changed = False
            for e in range(len(edges)):
                i, j = ei[e], ej[e]
                if known[i] and not known[j]:
                    T[j], known[j], changed = T[i] @ T_ij[e], True, True
                elif known[j] and not known[i]:
                    T[i], known[i], changed = T[j] @ np.linalg.inv(T_ij[e]), True, True
        if not known.all():
            raise IslamError(f"pose graph {name}: {int((~known).sum())} poses are not connected to the first")
    return PoseGraph3D(np.asarray(keys, dtype=np.int64), T, ei, ej, T_ij, info, name=name)
