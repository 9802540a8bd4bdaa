import time, numpy as np, sys
from islam_gtsam.config import load_config
from islam_gtsam.data.detect import open_sequence
from islam_gtsam.loop.detector import extract_features, LoopStats, retrieve
from islam_gtsam.loop.features import make_orb, detect_orb, extract_frame
from islam_gtsam.loop.vocabulary import train_vocabulary
from islam_gtsam.loop.verify import verify_pair
cfg = load_config("synthetic", {})
seq = open_sequence(sys.argv[1], cfg.data)
ids = np.arange(0, 120, 4)
c = time.thread_time
t=c(); imgs=[seq.stereo(int(k)) for k in ids]; print("read+rectify ms/frame", 1e3*(c()-t)/len(ids))
orb = make_orb(cfg.loop)
t=c(); [detect_orb(orb, l) for l,r in imgs]; print("ORB left ms", 1e3*(c()-t)/len(ids))
t=c(); feats=[extract_frame(orb, l, r, seq.camera, seq.baseline_m, cfg.loop) for l,r in imgs]; print("features (ORB L+R + stereo) ms", 1e3*(c()-t)/len(ids))
t=c(); vocab = train_vocabulary([f.descriptors for f in feats], cfg.loop.vocabulary_words, cfg.loop.vocabulary_iterations, cfg.loop.vocabulary_samples, np.random.default_rng(0)); print("vocab s", c()-t)
t=c(); bows=np.stack([vocab.transform(f.descriptors) for f in feats]); print("bow ms/frame", 1e3*(c()-t)/len(ids))
n=0; t=c()
for q in range(len(ids)):
    for m in range(0, q-3, 5):
        verify_pair(int(ids[m]), int(ids[q]), feats[m], feats[q], seq.camera.K, seq.T_body_cam0, cfg.loop, seq.baseline_m); n+=1
print("verify ms each", 1e3*(c()-t)/max(1,n), n)
import cProfile, pstats
def run():
    for q in range(len(ids)):
        for m in range(0, q-3, 5):
            verify_pair(int(ids[m]), int(ids[q]), feats[m], feats[q], seq.camera.K, seq.T_body_cam0, cfg.loop, seq.baseline_m)
cProfile.run("run()", "/tmp/loops_vprof")
pstats.Stats("/tmp/loops_vprof").sort_stats("tottime").print_stats(12)
