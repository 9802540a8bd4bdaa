"""Stage loops: loop closures detected, verified and checked against the run's odometry before they
enter the graph (DESIGN.md section 8), recorded in loops.json (loop/record.py), and the record updated
when the back-end switches edges off (gnc / dcs)."""

from __future__ import annotations

import dataclasses
import time

from islam_gtsam.io_utils import write_json_atomic
from islam_gtsam.loop import detect_loops, network_edges
from islam_gtsam.loop.odometry import loop_odometry
from islam_gtsam.loop.record import LoopRecord, frame_truth
from islam_gtsam.run_state import LOOPS_FILE
from islam_gtsam.stages.context import RunContext


def loop_stage(ctx: RunContext, sequence, problem, proposals=None, vo=None):
    """Stage loops: detect, verify and check loop closures against the run's VO (loop/consistency.py);
    with loop.measurement network, measure the accepted pairs with the VO network (loop/network_edges.py).
    Returns (the problem with the loop edges, the network's pair inputs by (i, j) or None); loops.json
    written (loop/record.py)."""
    ctx.state.stage("loops")
    t0 = time.perf_counter()
    ctx.progress("loops", 0, 1)
    odometry = loop_odometry(
        problem.T_vo,
        problem.vo_valid,
        ctx.cfg.loop,
        problem.dt_s,
        problem.dR_imu if sequence.imu is not None else None,
        problem.imu_valid,
        ctx.cfg.frontend.imu.gyro_noise_density,
    )
    detection = detect_loops(sequence, ctx.cfg.loop, seed=ctx.cfg.seed, odometry=odometry, proposals=proposals)
    network = None
    if ctx.cfg.loop.measurement == "network" and vo is not None:
        network = network_edges.measure_loop_edges(
            vo, sequence, detection.edges, problem.T_vo, problem.vo_valid, ctx.cfg.loop, ctx.cfg.backend
        )
        network_edges.apply_to_detection(detection, network)
    ctx.progress("loops", 1, 1)
    ctx.timed("loops", len(sequence), t0)
    ctx.loops = record = LoopRecord(
        detection, frame_truth(sequence), sequence.T_body_cam0, float(sequence.baseline_m), len(problem.loops)
    )
    record.measurement = ctx.cfg.loop.measurement
    if network is not None:
        record.measurements = network.as_dict()
        counts = network.counts()
        ctx.note(
            f"loop edges by the VO network: {counts['network']} network, {counts['pnp-fallback']} PnP fallback, "
            f"{counts['dropped']} dropped (network and PnP disagree)"
        )
    write_loops(ctx)
    st = detection.stats
    ctx.note(
        f"loop closure: {len(detection.edges)} loop edges accepted of {len(detection.candidates)} proposed, "
        f"{st.verified} verified (rejected by: {st.rejected_by or 'none'}) over {st.frames} frames ({LOOPS_FILE})"
    )
    return (
        dataclasses.replace(problem, loops=list(problem.loops) + list(detection.edges)),
        None if network is None else network.inputs,
    )


def write_loops(ctx: RunContext) -> None:
    """loops.json of the loop stage's record (ctx.loops), where the pass writes a run folder."""
    assert ctx.loops is not None, "write_loops follows the loop stage"
    record = ctx.loops.build(ctx.cfg.loop, ctx.timings["loops"].seconds if "loops" in ctx.timings else None)
    if ctx.out_dir is not None:  # learning_setup runs the first pass without a run folder
        ctx.state.add_file("loops", write_json_atomic(ctx.out_dir / LOOPS_FILE, record))


def loops_after_solve(ctx: RunContext, problem, solved):
    """The problem without the loop edges the back-end switched off (gnc / dcs), loops.json rewritten."""
    assert ctx.loops is not None, "loops_after_solve follows the loop stage"
    problem = ctx.loops.after_solve(problem, solved)
    if ctx.loops.switched_off is not None:
        method, off, accepted = ctx.loops.switched_off
        write_loops(ctx)
        if off:
            ctx.note(
                f"loop closure: the back-end ({method}) switched off {off} of {accepted} loop edges ({LOOPS_FILE})"
            )
    return problem
