"""A trainer run in its own process (the kill-and-resume test SIGKILLs it): python -m tests.learning._train_script OUT ITERS SLEEP_S"""

from __future__ import annotations

import sys
import time

import torch

from tests.learning._standin import make_trainer

if __name__ == "__main__":
    torch.set_num_threads(1)
    out, iters, sleep_s = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    trainer = make_trainer(out, iters)
    trainer.run(callback=lambda row: time.sleep(sleep_s))
