import numpy as np, time, cProfile, pstats
from islam_gtsam.backend.synthetic import make_synthetic_problem
from islam_gtsam.backend.robust import _lm_round
from islam_gtsam.config import BackendConfig
import islam_gtsam.backend.graph as G
sp = make_synthetic_problem("euroc", 600, num_loops=60, loop_outlier_fraction=0.3, seed=3)
cfg = BackendConfig(use_covariances=True, loop_robust="none")
g, idx, vals, st, _ = _lm_round(sp.problem, cfg, None, True)
t=time.time(); G.build_graph(sp.problem, cfg, validate=False); print("build", time.time()-t)
cProfile.run("_lm_round(sp.problem, cfg, vals, False, 4)", "/tmp/loops_prof")
pstats.Stats("/tmp/loops_prof").sort_stats("cumtime").print_stats(15)
