import numpy as np, time, logging, dataclasses
logging.basicConfig(level=logging.INFO)
from islam_gtsam.backend.synthetic import make_synthetic_problem, without_loops
from islam_gtsam.backend.solvers import solve
from islam_gtsam.config import BackendConfig, LoopConfig
def ate(T, Tt): return float(np.sqrt(np.mean(np.sum((T[:, :3, 3] - Tt[:, :3, 3]) ** 2, axis=1))))
sp = make_synthetic_problem("euroc", 600, num_loops=60, loop_outlier_fraction=0.3, seed=3)
print(sp.problem.loops[0].covariance.diagonal(), sp.loop_outlier.sum())
cfg = BackendConfig(use_covariances=True)
for name, lc in [("none-huber", None), ("gnc", LoopConfig()), ("dcs", LoopConfig(robust="dcs"))]:
    t=time.time(); r = solve(sp.problem, cfg, lc); dt=time.time()-t
    info = r.info.get("robust_loops")
    off = set(info["switched_off"]) if info else set()
    out = set(np.flatnonzero(sp.loop_outlier))
    print(name, "ate %.3f"%ate(r.T_world_body, sp.T_world_body), "time %.2f"%dt, "off", len(off), "outliers caught", len(off & out), "of", len(out), "rounds", len(info["rounds"]) if info else 0)
r = solve(without_loops(sp).problem, cfg); print("no loops ate %.3f"%ate(r.T_world_body, sp.T_world_body))
