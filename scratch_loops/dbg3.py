import numpy as np, cv2
from islam_gtsam.loop.detector import extract_features, LoopStats
from islam_gtsam.loop.verify import verify_pair, match_descriptors, camera_relative_pose, _pose_from_rt, invert_se3
from islam_gtsam.loop.synthetic import revisit_sequence, rotation_error_deg
from islam_gtsam.config import LoopConfig
from islam_gtsam.geometry.lie import so3_log
CFG = LoopConfig(min_frame_gap=16, vocabulary_words=200, vocabulary_samples=8000)
rs = revisit_sequence(laps=1.45, period_s=8.0, rate_hz=4.0)
pairs=[(0,29),(0,30),(0,32),(1,33),(5,37),(9,41),(14,46)]
ids=sorted({a for p in pairs for a in p}); K=rs.sequence.camera.K
feats=dict(zip(ids, extract_features(rs.sequence, np.array(ids), CFG, LoopStats())))
for m,q in pairs:
    v=verify_pair(m,q,feats[m],feats[q],K,rs.sequence.T_body_cam0,CFG,rs.sequence.baseline_m)
    # backward: query 3-D points seen in the match image
    fm,fq=feats[m],feats[q]; dq=np.flatnonzero(fq.has_depth)
    pr=match_descriptors(fm.descriptors, fq.descriptors[dq], CFG.ratio_test, CFG.max_hamming)
    P=fq.points_cam0[dq[pr[:,1]]]; uv=fm.keypoints_px[pr[:,0]]
    ok,rv,tv,inl=cv2.solvePnPRansac(P,uv,K,None,iterationsCount=300,reprojectionError=3.0,confidence=0.999,flags=cv2.SOLVEPNP_EPNP)
    T_cm_cq=_pose_from_rt(rv,tv); T_cq_cm_b=invert_se3(T_cm_cq)
    T_cq_cm_f=camera_relative_pose(v.T_bm_bq, rs.sequence.T_body_cam0)
    D=invert_se3(T_cq_cm_f)@T_cq_cm_b
    print(m,q,"err %.2f"%rotation_error_deg(rs.relative_pose(m,q), v.T_bm_bq), "fwd-bwd rot %.2f deg trans %.3f"%(np.degrees(np.linalg.norm(so3_log(D[:3,:3]))), np.linalg.norm(D[:3,3])), "inl", len(inl) if inl is not None else 0)
