import json, numpy as np
from islam_gtsam.config import load_config
from islam_gtsam.data.detect import open_sequence
from islam_gtsam.data.trajectory_io import read_trajectory
from islam_gtsam.geometry.lie import invert_se3
run="/tmp/loops_runs/k2330_after"
cfg = load_config(run+"/config.yaml")
seq = open_sequence("/work/cache/renders/kitti_00_f2330-3430_640x192_seed0", cfg.data)
T = seq.groundtruth_at_frames().T_world_body
vo = T
d=json.load(open(run+"/loops.json"))
for c in d['candidates']:
    if (c['i'],c['j']) in [(812,862),(810,864),(812,868),(824,874),(20,988),(94,538)]:
        Z=np.array(c['T_bi_bj']); Tt=invert_se3(T[c['i']])@T[c['j']]; To=invert_se3(vo[c['i']])@vo[c['j']]
        print(c['i'],c['j'],"edge t",Z[:3,3].round(2),"true t",Tt[:3,3].round(2),"vo t",To[:3,3].round(2))
sp = np.linalg.norm(np.diff(T[:,:3,3],axis=0),axis=1)
print("speed m/frame around 812-874:", sp[805:880].round(2))
