"""`islam-gtsam solve-g2o`: a consistent pose graph with perturbed vertices is solved back to its
truth (cost to ~0, first vertex fixed), in 2-D and 3-D, and the written file keeps the ids."""

from __future__ import annotations

import numpy as np
import pytest

from islam_gtsam.backend.solve_g2o import solve_g2o
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, make_se3, so3_exp


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()


def _truth_3d(n: int = 8) -> np.ndarray:
    rng = np.random.default_rng(1)
    T = [np.eye(4)]
    for _ in range(n - 1):
        T.append(T[-1] @ make_se3(so3_exp(rng.normal(0, 0.3, 3)), rng.normal(0, 1.0, 3)))
    return np.stack(T)


def _write_3d(path, T_true, T_init, ids, edges):
    info = " ".join(f"{v:g}" for r in range(6) for c, v in enumerate(np.eye(6)[r] * 100.0) if c >= r)
    lines = []
    for i, T in zip(ids, T_init):
        lines.append(f"VERTEX_SE3:QUAT {i} " + " ".join(f"{v:.17g}" for v in (*T[:3, 3], *_quat_xyzw(T[:3, :3]))))
    for a, b in edges:
        rel = invert_se3(T_true[a]) @ T_true[b]
        lines.append(
            f"EDGE_SE3:QUAT {ids[a]} {ids[b]} "
            + " ".join(f"{v:.17g}" for v in (*rel[:3, 3], *_quat_xyzw(rel[:3, :3])))
            + " "
            + info
        )
    path.write_text("\n".join(lines) + "\n")


def test_3d_graph_is_solved_to_its_truth_and_written_with_its_ids(tmp_path):
    from islam_gtsam.data.g2o import read_g2o_3d

    T_true = _truth_3d()
    rng = np.random.default_rng(2)
    T_init = T_true.copy()
    T_init[1:] = np.stack([T @ make_se3(so3_exp(rng.normal(0, 0.05, 3)), rng.normal(0, 0.2, 3)) for T in T_true[1:]])
    ids = [10 + 3 * k for k in range(len(T_true))]
    edges = [(k, k + 1) for k in range(len(T_true) - 1)] + [(0, 5), (2, 7)]
    _write_3d(tmp_path / "g.g2o", T_true, T_init, ids, edges)
    sol = solve_g2o(tmp_path / "g.g2o", tmp_path / "out.g2o")
    assert sol.dim == 3 and sol.vertices == 8 and sol.edges == len(edges)
    assert sol.cost_initial > 1.0 and sol.cost < 1e-8
    solved = read_g2o_3d(tmp_path / "out.g2o")
    assert solved.vertex_ids.tolist() == ids
    np.testing.assert_allclose(solved.T_world_vertex, T_true, atol=1e-7)  # full precision written
    edges_in = [l for l in (tmp_path / "g.g2o").read_text().splitlines() if l.startswith("EDGE")]
    assert [l for l in (tmp_path / "out.g2o").read_text().splitlines() if l.startswith("EDGE")] == edges_in


def test_2d_graph_is_solved(tmp_path):
    poses = np.array([[0, 0, 0], [1, 0, np.pi / 2], [1, 1, np.pi], [0, 1, -np.pi / 2]], dtype=float)

    def rel(a, b):
        c, s = np.cos(poses[a, 2]), np.sin(poses[a, 2])
        d = poses[b, :2] - poses[a, :2]
        return (
            c * d[0] + s * d[1],
            -s * d[0] + c * d[1],
            np.arctan2(np.sin(poses[b, 2] - poses[a, 2]), np.cos(poses[b, 2] - poses[a, 2])),
        )

    init = poses + [[0, 0, 0], [0.2, -0.1, 0.1], [-0.1, 0.3, -0.2], [0.2, 0.2, 0.1]]
    lines = [f"VERTEX_SE2 {k} {x} {y} {t}" for k, (x, y, t) in enumerate(init)]
    for a, b in [(0, 1), (1, 2), (2, 3), (3, 0)]:
        lines.append(f"EDGE_SE2 {a} {b} " + " ".join(f"{v:.17g}" for v in rel(a, b)) + " 100 0 0 100 0 100")
    (tmp_path / "g2.g2o").write_text("\n".join(lines) + "\n")
    sol = solve_g2o(tmp_path / "g2.g2o", tmp_path / "o2.g2o")
    assert sol.dim == 2 and sol.cost_initial > 1.0 and sol.cost < 1e-10 and sol.converged
    capped = solve_g2o(tmp_path / "g2.g2o", max_iterations=1)
    assert not capped.converged and "--max-iterations 1" in capped.warnings[-1]
    out = [line.split() for line in (tmp_path / "o2.g2o").read_text().splitlines() if line.startswith("VERTEX_SE2")]
    np.testing.assert_allclose(np.array([[float(v) for v in r[2:5]] for r in out])[:, :2], poses[:, :2], atol=1e-8)


def test_an_edge_only_file_gets_its_vertices(tmp_path):
    lines = ["EDGE_SE2 0 1 1 0 0 100 0 0 100 0 100", "EDGE_SE2 1 2 1 0 0 100 0 0 100 0 100"]
    (tmp_path / "e.g2o").write_text("\n".join(lines) + "\n")
    solve_g2o(tmp_path / "e.g2o", tmp_path / "eo.g2o")
    text = (tmp_path / "eo.g2o").read_text().splitlines()
    assert [l.split()[:2] for l in text if l.startswith("VERTEX")] == [["VERTEX_SE2", str(k)] for k in range(3)]
    assert [l for l in text if l.startswith("EDGE")] == lines


def test_not_a_pose_graph_is_one_line(tmp_path):
    (tmp_path / "x.g2o").write_text("hello\n")
    with pytest.raises(IslamError, match="not a g2o pose graph"):
        solve_g2o(tmp_path / "x.g2o")
    with pytest.raises(IslamError, match="file not found"):
        solve_g2o(tmp_path / "absent.g2o")


def test_cli_prints_the_cost_and_refuses_a_users_file(tmp_path, capsys):
    from islam_gtsam.cli import main

    _write_3d(tmp_path / "g.g2o", _truth_3d(4), _truth_3d(4), [0, 1, 2, 3], [(0, 1), (1, 2), (2, 3)])
    with pytest.raises(SystemExit) as exc:
        main(["solve-g2o", str(tmp_path / "g.g2o"), "-o", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert exc.value.code in (0, None) and "cost" in out and (tmp_path / "o" / "g_optimized.g2o").is_file()
    (tmp_path / "mine.g2o").write_text("x\n")
    with pytest.raises(SystemExit) as exc:
        main(["solve-g2o", str(tmp_path / "g.g2o"), "-o", str(tmp_path / "mine.g2o")])
    assert exc.value.code == 1 and "not written by islam-gtsam" in capsys.readouterr().err
