"""Imperative learning: one-step and unrolled bilevel gradients through the PVGO, the alternating
trainer, checkpoints.

- measurements: live (differentiable) front-end measurements and their detached PVGOProblem;
- one_step: U at the converged P* (torch or GTSAM's linearization), the paper's one-step gradient;
- unrolled: the baseline that differentiates through K torch Gauss-Newton steps;
- trainer: ImperativeTrainer (checkpoint every iteration, resume, metrics.csv, Fig. 4 plot);
- checkpoint: atomic, validated checkpoints.
"""
