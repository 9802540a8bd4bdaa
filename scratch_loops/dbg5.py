import numpy as np, dataclasses
from islam_gtsam.loop import detect_loops
from islam_gtsam.loop.synthetic import revisit_sequence
from islam_gtsam.config import LoopConfig, BackendConfig
from islam_gtsam.backend import solve
from islam_gtsam.backend.synthetic import SyntheticNoise, make_problem_from_groundtruth
from islam_gtsam.data.sequence import GroundTruth
from islam_gtsam.evaluation.metrics import ate
from islam_gtsam.geometry.lie import se3_exp
CFG = LoopConfig(min_frame_gap=16, vocabulary_words=200, vocabulary_samples=8000)
rs = revisit_sequence(laps=1.45, period_s=8.0, rate_hz=4.0)
det = detect_loops(rs.sequence, CFG)
truth = GroundTruth(rs.sequence.t_ns, rs.T_world_body, rs.v_world)
noise = SyntheticNoise(vo_rot_rad=0.01, vo_trans_m=0.02, imu_rot_rad=0.01, imu_dp_m=0.02, imu_dv_m_s=0.05)
problem, _ = make_problem_from_groundtruth(truth, noise=noise, seed=0)
bias = se3_exp(np.array([0.0, 0.0, np.radians(1.0), 0.0, 0.0, 0.0]))
problem = dataclasses.replace(problem, T_vo=problem.T_vo @ bias)
cfg = BackendConfig()
w = solve(problem, cfg)
for name, lc in [("huber", None), ("gnc", LoopConfig()), ("dcs", LoopConfig(robust="dcs"))]:
    r = solve(dataclasses.replace(problem, loops=det.edges), cfg, lc)
    info = r.info.get("robust_loops")
    print(name, ate(rs.T_world_body, r.T_world_body)[0]["rmse"], ate(rs.T_world_body, w.T_world_body)[0]["rmse"], [det.edges[k].i for k in info["switched_off"]] if info else None, [det.edges[k].j for k in info["switched_off"]] if info else None)
good = [e for e in det.edges if (e.i, e.j) not in [(0,29),(0,30)]]
r = solve(dataclasses.replace(problem, loops=good), cfg); print("oracle-ish", ate(rs.T_world_body, r.T_world_body)[0]["rmse"])
