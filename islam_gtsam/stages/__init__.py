"""The stages of one run of the system, each timed and reported through `progress(stage, done, total)`.

    context.py     RunContext (config, run folder, timings, notes) and Estimates (one pass's results)
    first_pass.py  read, vo, imu, backend: the first pass over a sequence (run_sequence, learning_setup,
                   online.py); the problem assembly of the front-end's measurements; every solve
    loops.py       loops: detection, verification, consistency, loops.json
    imperative.py  learning: the imperative iterations and the adapted networks' second pass
    outputs.py     eval, metrics.json, report.md, the RunResult

`islam_gtsam.pipeline.run_sequence` orders them; this package holds no run-level control flow.
"""
