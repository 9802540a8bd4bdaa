"""g2o 3D pose-graph reader against gtsam.readG2o (the reference) and hand-made files."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from islam_gtsam.data.g2o import information_g2o_to_gtsam, pose_graph_factors, read_g2o_3d
from islam_gtsam.errors import IslamError


@pytest.mark.slow
def test_parking_garage_equals_gtsam_readg2o(real_data):
    path = real_data("pose_graphs/parking-garage.g2o")
    ours = read_g2o_3d(path)
    ref_graph, ref_values = gtsam.readG2o(str(path), True)
    assert ours.num_vertices == ref_values.size() == 1661 and ours.num_edges == ref_graph.size() == 6275
    for n in (0, 1, 800, 1660):
        key = int(ours.vertex_ids[n])
        np.testing.assert_allclose(ours.T_world_vertex[n], ref_values.atPose3(key).matrix(), atol=1e-9)
    for e in (0, 1, 3000, 6274):
        f = (
            gtsam.BetweenFactorPose3.cast(ref_graph.at(e))
            if hasattr(gtsam.BetweenFactorPose3, "cast")
            else ref_graph.at(e)
        )
        i, j = f.keys()
        assert (ours.vertex_ids[ours.edge_i[e]], ours.vertex_ids[ours.edge_j[e]]) == (i, j)
        np.testing.assert_allclose(ours.T_i_j[e], f.measured().matrix(), atol=1e-9)
        np.testing.assert_allclose(ours.information[e], f.noiseModel().information(), rtol=1e-9, atol=1e-9)
    nfg, values = pose_graph_factors(ours)
    assert 2 * nfg.error(values) == pytest.approx(2 * ref_graph.error(ref_values), rel=1e-12)


def test_information_is_permuted_with_cross_terms(tmp_path):
    """A hand-made edge whose information has t-r cross terms: I_gtsam = P I_g2o P^T."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    info_g2o = A @ A.T + 6 * np.eye(6)
    upper = " ".join(f"{x:.17g}" for x in info_g2o[np.triu_indices(6)])
    text = (
        "# comment\nVERTEX_SE3:QUAT 7 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 3 1 2 3 0 0 0.7071067811865476 0.7071067811865476\n"
        f"FIX 7\nEDGE_SE3:QUAT 7 3 1 2 3 0 0 0.7071067811865476 0.7071067811865476 {upper}\n"
    )
    path = tmp_path / "tiny.g2o"
    path.write_text(text)
    g = read_g2o_3d(path)
    np.testing.assert_array_equal(g.vertex_ids, [3, 7])
    assert (g.edge_i[0], g.edge_j[0]) == (1, 0)
    P = np.zeros((6, 6))
    P[[0, 1, 2, 3, 4, 5], [3, 4, 5, 0, 1, 2]] = 1.0
    np.testing.assert_allclose(g.information[0], P @ info_g2o @ P.T, rtol=1e-12)
    np.testing.assert_allclose(information_g2o_to_gtsam(info_g2o)[:3, :3], info_g2o[3:, 3:])
    np.testing.assert_allclose(information_g2o_to_gtsam(info_g2o)[:3, 3:], info_g2o[3:, :3])
    ref_graph, _ = gtsam.readG2o(str(path), True)
    np.testing.assert_allclose(ref_graph.at(0).noiseModel().information()[:3, :3], g.information[0][:3, :3])
    R = g.T_i_j[0][:3, :3]
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


@pytest.mark.parametrize(
    "text, match",
    [
        ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0\n", "line 1"),
        ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 5 0 0 0 0 0 0 1 " + "1 " * 21 + "\n", "vertex 5"),
        ("VERTEX_SE2 0 0 0 0\n", "2D"),
        ("# nothing\n", "no VERTEX_SE3"),
        ("VERTEX_SE3:QUAT 0 nan 0 0 0 0 0 1\n", "NaN"),
    ],
)
def test_malformed_files_are_islam_errors(tmp_path, text, match):
    path = tmp_path / "bad.g2o"
    path.write_text(text)
    with pytest.raises(IslamError, match=match):
        read_g2o_3d(path)
    with pytest.raises(IslamError, match="does not exist"):
        read_g2o_3d(tmp_path / "absent.g2o")


def test_toro_file_through_gtsam_chains_initial_poses():
    """gtsam's sphere2500.txt (TORO EDGE3, no vertices): poses chained from the edges."""
    from islam_gtsam.data.g2o import pose_graph_from_gtsam

    path = gtsam.findExampleDataFile("sphere2500.txt")
    ref_graph, ref_values = gtsam.readG2o(path, True)
    assert ref_values.size() == 0
    g = pose_graph_from_gtsam(ref_graph, None, "sphere2500")
    assert g.num_vertices == 2500 and g.num_edges == 4949
    np.testing.assert_allclose(g.T_world_vertex[0], np.eye(4))
    first = ref_graph.at(0)
    assert tuple(first.keys()) == (0, 1)
    np.testing.assert_allclose(g.T_world_vertex[1], first.measured().matrix(), atol=1e-12)
    np.testing.assert_allclose(g.information[0], first.noiseModel().information())
    values = gtsam.Values()
    for key, T in zip(g.vertex_ids, g.T_world_vertex):
        values.insert(int(key), gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3].copy()))
    nfg, ours_values = pose_graph_factors(g)
    # Chaining satisfies every odometry edge exactly, so only the loop edges carry cost at the start.
    assert 2 * nfg.error(ours_values) == pytest.approx(2 * ref_graph.error(values), rel=1e-9)
