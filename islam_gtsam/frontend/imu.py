"""IMU module: denoiser -> preintegration per camera interval, producing the PVGO's IMU arrays.

`ImuFrontend.measure(imu, t_cam_ns)` returns torch tensors (differentiable into the denoiser);
they reach the back-end as part of `frontend.measurements.Measurements` (whose `sanitize()` is the
one rule for flagged intervals); `.to_problem_arrays()` gives the sanitized float64 arrays alone.
Every interval is checked before it leaves: finite, and bounded by physically
plausible rates (a body that turns faster than `max_rate_rad_s` or accelerates more than
`max_accel_m_s2` is a bad log, not a motion); an interval failing a check is flagged in `valid`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from islam_gtsam.config import DataConfig, ImuConfig
from islam_gtsam.data.sequence import ImuSamples
from islam_gtsam.errors import IslamError
from islam_gtsam.frontend.imu_denoiser import ImuDenoiser, denoise_sequence, sequence_windows
from islam_gtsam.frontend.measurements import INVALID_SIGMA, sanitize_imu  # noqa: F401 (INVALID_SIGMA re-exported)
from islam_gtsam.frontend.preintegration import Preintegrated, Scheme, preintegrate
from islam_gtsam.frontend.torch_lie import so3_log
from islam_gtsam.geometry.lie import compose_chain, so3_exp

log = logging.getLogger(__name__)

LEVEL_WINDOW_S = 0.5  # accelerometer averaging window that levels the first pose without ground truth
# IMU samples kept beyond the frame span: the denoiser's warm-up context and the interpolation at
# the interval ends need a few samples outside [t_first, t_last]
IMU_MARGIN_S = 0.25


@dataclass
class ImuMeasurements:
    """Per-interval IMU measurements of K = N - 1 frame pairs (torch).

    Attributes: dt_s [K]; dR [K, 3, 3] R_bk_bk+1; dp, dv [K, 3] in body frame k (no gravity);
    cov [K, 9, 9] [phi, dp, dv] in the frame-k convention of preintegration.py (R = dR Exp(phi),
    dp, dv additive in body frame k) or None; valid [K] bool; bias_jac [K, 9, 6] the deltas'
    first-order bias Jacobians (Preintegrated.bias_jac) or None; bias_hat [K, 6] ([acc, gyro], float64
    numpy, detached) the biases the preintegration of each interval removed (the denoiser's estimate and
    any given bias, time-averaged over the interval: PVGOProblem.bias_hat) or None (none removed).
    """

    dt_s: torch.Tensor
    dR: torch.Tensor
    dp: torch.Tensor
    dv: torch.Tensor
    cov: torch.Tensor | None
    valid: torch.Tensor
    bias_jac: torch.Tensor | None = None
    bias_hat: np.ndarray | None = None

    def to_problem_arrays(self) -> dict[str, np.ndarray | None]:
        """float64 numpy arrays keyed as PVGOProblem's fields (plus 'imu_valid').

        Flagged intervals never carry their (possibly non-finite) numbers on: they become the
        zero-motion delta with an uninformative covariance (INVALID_SIGMA^2 on the diagonal) and
        zero bias Jacobians, by the rule of `Measurements.sanitize` (frontend/measurements.py).
        """

        def np64(x: torch.Tensor | None) -> np.ndarray | None:
            return None if x is None else x.detach().cpu().double().numpy().copy()

        dR, dp, dv, cov, valid, bias_jac = sanitize_imu(
            np64(self.dR), np64(self.dp), np64(self.dv), np64(self.cov), self.valid, np64(self.bias_jac)
        )
        return {
            "dt_s": np64(self.dt_s),
            "dR_imu": dR,
            "dp_imu": dp,
            "dv_imu": dv,
            "cov_imu": cov,
            "imu_valid": valid,
            "bias_jac": bias_jac,
            "bias_hat": None if self.bias_hat is None else np.asarray(self.bias_hat, dtype=np.float64).copy(),
        }


def standstill_duration_s(
    imu: ImuSamples,
    t0_ns: int,
    min_s: float = 0.5,
    max_s: float = 30.0,
    block_s: float = 0.1,
    n_sigma: float = 4.0,
    gyro_psd: float = 1.6968e-4**2,
    acc_psd: float = 2.0e-3**2,
) -> float:
    """How long the body stands still from t0_ns (s), min_s to max_s: what a static initialization averages.

    The first min_s are assumed still (the levelling window's assumption); the standstill extends block
    by block (block_s) while every block's mean gyro and specific force stays within n_sigma of the
    standstill's running mean, in units of the noise of a block mean. That noise comes from the first
    min_s and from the block itself (the larger): the white-noise variance by successive differences
    (von Neumann; never below the datasheet PSD x rate), which sees a drone's rotor vibration (5-25x
    the datasheet on EuRoC, changing as the rotors spin up) but not a slow motion. The first block that moves ends the standstill: a motion of ~n_sigma block sigmas (a few
    mrad/s, a few cm/s^2 on a quiet IMU) is detected within one block.
    """
    t0_ns = int(t0_ns)
    window = imu.between(t0_ns, t0_ns + int(max_s * 1e9))
    if len(window) < 4:
        return float(min_s)
    dt_s = float(np.median(np.diff(window.t_ns))) * 1e-9 if len(window) > 1 else 0.005
    x = np.concatenate([np.asarray(window.gyro_rad_s, float), np.asarray(window.accel_m_s2, float)], 1)
    L = max(2, int(round(block_s / dt_s)))
    n0 = max(2 * L, int(round(min_s / dt_s)))
    nb = len(x) // L
    if nb * L <= n0:
        return float(min_s)
    head = x[:n0]
    white = 0.5 * np.mean(np.diff(head, axis=0) ** 2, axis=0)
    floor = np.array([gyro_psd] * 3 + [acc_psd] * 3) / dt_s
    blocks = x[: nb * L].reshape(nb, L, 6)
    means = blocks.mean(1)
    # each block's own white noise as well: a drone's vibration changes as its rotors spin up
    white_block = 0.5 * np.mean(np.diff(blocks, axis=1) ** 2, axis=1)
    sigma_block = np.sqrt(np.maximum(np.maximum(white, floor), white_block) / L)
    first = n0 // L
    total = means[:first].sum(0)
    count = first
    for b in range(first, nb):
        if np.any(np.abs(means[b] - total / count) > n_sigma * sigma_block[b]):
            break
        total += means[b]
        count += 1
    return float(max(min_s, count * L * dt_s))


def interval_means(t_imu_ns: np.ndarray, x: np.ndarray, t_cam_ns: np.ndarray) -> np.ndarray:
    """Time average over each camera interval [t_k, t_k+1] of per-sample values x [M, d] held from their
    sample time to the next (the zero-order hold of the 'euler' preintegration): [N-1, d] float64."""
    t = np.asarray(t_imu_ns, dtype=np.int64)
    x = np.asarray(x, dtype=np.float64)
    rel = (t - t[0]).astype(np.float64) * 1e-9
    area = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x[:-1] * np.diff(rel)[:, None], 0)])

    def integral(tq_ns: np.ndarray) -> np.ndarray:
        tq = (np.asarray(tq_ns, dtype=np.int64) - t[0]).astype(np.float64) * 1e-9
        i = np.clip(np.searchsorted(rel, tq, side="right") - 1, 0, len(t) - 1)
        return area[i] + x[i] * (tq - rel[i])[:, None]

    t_cam = np.asarray(t_cam_ns, dtype=np.int64)
    span = (t_cam[1:] - t_cam[:-1]).astype(np.float64)[:, None] * 1e-9
    return (integral(t_cam[1:]) - integral(t_cam[:-1])) / span


def gravity_aligned_rotation(
    imu: ImuSamples, t0_ns: int, gravity_world: np.ndarray, window_s: float = LEVEL_WINDOW_S
) -> np.ndarray:
    """R_world_body [3, 3] turning the mean specific force of [t0, t0 + window) onto -gravity (yaw 0).

    The body is assumed not to accelerate much over the window (the mean of a hovering or
    slowly moving body's specific force is -g): the usual static initialization of VIO.
    """
    window = imu.between(t0_ns, t0_ns + int(window_s * 1e9))
    if len(window) == 0:
        return np.eye(3)
    f_body = window.accel_m_s2.mean(axis=0)
    up_world = -np.asarray(gravity_world, dtype=np.float64)
    a, b = f_body / np.linalg.norm(f_body), up_world / np.linalg.norm(up_world)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:  # parallel or anti-parallel
        return np.eye(3) if c > 0 else so3_exp(np.pi * _orthogonal_unit(a))
    return so3_exp(axis / s * np.arctan2(s, c))


def _orthogonal_unit(a: np.ndarray) -> np.ndarray:
    v = np.cross(a, [1.0, 0.0, 0.0])
    if np.linalg.norm(v) < 1e-6:
        v = np.cross(a, [0.0, 1.0, 0.0])
    return v / np.linalg.norm(v)


def first_state(sequence) -> tuple[np.ndarray, np.ndarray | None]:
    """(T_world_body0 [4, 4], v_world0 [3] or None) of a run: the ground truth at the first frame; without
    it the origin, levelled by the accelerometer where there is an IMU (else the identity)."""
    gt = sequence.groundtruth_at_frames() if sequence.groundtruth is not None else None
    if gt is not None and len(gt) and int(gt.t_ns[0]) == int(sequence.t_ns[0]):
        v0 = None if gt.v_world is None else np.asarray(gt.v_world[0], dtype=np.float64)
        return np.asarray(gt.T_world_body[0], dtype=np.float64), v0
    T0 = np.eye(4)
    if sequence.imu is not None:
        # a static initialization: level over the whole standstill the log starts with, not only its
        # first LEVEL_WINDOW_S (0.5 s of a vibrating drone's accelerometer tilts the start by ~5 mrad)
        still_s = standstill_duration_s(sequence.imu, int(sequence.t_ns[0]), min_s=LEVEL_WINDOW_S)
        T0[:3, :3] = gravity_aligned_rotation(
            sequence.imu, int(sequence.t_ns[0]), sequence.gravity_world, window_s=still_s
        )
        log.info(
            "no ground truth at the first frame: start at the origin, levelled by the accelerometer "
            "over the first %.2f s (standstill)",
            still_s,
        )
    else:
        log.info("no ground truth at the first frame: trajectories start at the identity pose")
    return T0, None


def imu_window(sequence, margin_s: float = IMU_MARGIN_S) -> ImuSamples:
    """The IMU samples around the selected frames (a subset keeps the whole log otherwise); an
    IslamError when they do not cover every frame."""
    margin_ns = int(margin_s * 1e9)
    log_ = sequence.imu
    t_first, t_last = int(sequence.t_ns[0]), int(sequence.t_ns[-1])
    if len(log_) < 2 or log_.t_ns[0] > t_first or log_.t_ns[-1] < t_last:
        source = sequence.metadata.get("imu_source", sequence.root)
        span = f"{log_.t_ns[0] * 1e-9:.3f}..{log_.t_ns[-1] * 1e-9:.3f} s" if len(log_) else "no samples"
        raise IslamError(
            f"{source}: the IMU log spans {span}, the selected frames {t_first * 1e-9:.3f}.."
            f"{t_last * 1e-9:.3f} s; select frames inside the log (data.start_frame, --start-s, "
            "--max-frames)"
        )
    # widened to the samples around the ends: across an (allowed) gap at either end the window
    # still brackets the first and the last frame
    i0 = int(np.searchsorted(log_.t_ns, t_first - margin_ns, side="left"))
    i0 = min(i0, max(0, int(np.searchsorted(log_.t_ns, t_first, side="right")) - 1))
    i1 = int(np.searchsorted(log_.t_ns, t_last + margin_ns, side="left"))
    i1 = max(i1, min(len(log_), int(np.searchsorted(log_.t_ns, t_last, side="left")) + 1))
    return log_.between(int(log_.t_ns[i0]), int(log_.t_ns[i1 - 1]) + 1)


def dead_reckon_rotations(dR: np.ndarray, R_world_body0: np.ndarray) -> np.ndarray:
    """Chain preintegrated rotations [K, 3, 3] from R_world_body0 -> R_world_body [K + 1, 3, 3]."""
    return compose_chain(R_world_body0, dR)


class ImuFrontend:
    """Denoiser (optional) + preintegration.

    Args:
        denoiser: an ImuDenoiser or None (raw measurements, prior variances).
        config: the `frontend.imu` section (islam_gtsam/config.py holds its defaults; None = them):
            gyro_noise_density / accel_noise_density squared are the white-noise PSDs used when
            there is no denoiser (`gyro_psd`, `acc_psd`); preintegration_scheme ('euler' = gtsam's;
            see preintegration.py); window / context, the denoiser windowing.
        max_gap_s: largest allowed gap between IMU samples (data.max_imu_gap_s).
        max_rate_rad_s, max_accel_m_s2: plausibility bounds of the per-interval checks.
        smooth_bias: the denoiser's bias filter uses the whole log (a smoother, default: `measure`
            sees the whole log at once) instead of only the past (causal).
        dtype: float64 by default: the deltas go straight into the float64 back-end.
        config.rest_max_vo_speed_m_s: after `set_vo_motion`, IMU samples of camera intervals (and of their
            neighbours) where the VO moves faster than this never count as rest evidence of the
            denoiser's bias filter. Why: to an accelerometer and a gyro, driving straight at a
            constant speed is a standstill (no rotation, |f| = g), and a long, gentle highway bend or
            a slow speed change is a standstill with a wrong bias; only the camera sees the motion.
    """

    def __init__(
        self,
        denoiser: ImuDenoiser | None = None,
        config: ImuConfig | None = None,
        max_gap_s: float = DataConfig.max_imu_gap_s,
        max_rate_rad_s: float = 20.0,
        max_accel_m_s2: float = 160.0,
        dtype: torch.dtype = torch.float64,
        smooth_bias: bool = True,
    ):
        config = config or ImuConfig()
        if config.gyro_noise_density <= 0 or config.accel_noise_density <= 0:
            raise IslamError("frontend.imu.gyro_noise_density and accel_noise_density must be positive")
        self.config = config
        self.denoiser = denoiser
        self.gyro_psd, self.acc_psd = config.gyro_noise_density**2, config.accel_noise_density**2
        self.scheme: Scheme = config.preintegration_scheme
        self.window, self.context = config.window, config.context
        self.max_gap_s = max_gap_s
        self.max_rate_rad_s, self.max_accel_m_s2 = max_rate_rad_s, max_accel_m_s2
        self.dtype = dtype
        self.smooth_bias = bool(smooth_bias)
        if not config.rest_max_vo_speed_m_s > 0:
            raise IslamError(f"frontend.imu.rest_max_vo_speed_m_s must be positive, got {config.rest_max_vo_speed_m_s}")
        self.rest_max_vo_speed_m_s = float(config.rest_max_vo_speed_m_s)
        self._vo_moving: tuple[np.ndarray, np.ndarray] | None = None  # (t_cam_ns [N], moving [N - 1])

    def set_vo_motion(self, t_cam_ns: np.ndarray, T_vo: np.ndarray, vo_valid: np.ndarray | None = None) -> int:
        """Veto the denoiser's rests where the VO says the body moves; every later `measure` uses it.

        t_cam_ns [N]: frame times; T_vo [N - 1, 4, 4]: the VO's relative motions (any frame: only
        |t| / dt is read); vo_valid [N - 1]: pairs the VO vouches for (a flagged pair vetoes nothing:
        the IMU's own test decides there). An interval moving faster than rest_max_vo_speed_m_s, and
        its two neighbours (a standstill's edges), give no rest evidence. Returns the number of
        vetoed intervals.
        """
        t = np.asarray(t_cam_ns, dtype=np.int64)
        T = np.asarray(T_vo, dtype=np.float64)
        if t.ndim != 1 or T.shape != (len(t) - 1, 4, 4):
            raise IslamError(f"set_vo_motion needs N frame times and N - 1 motions, got {t.shape} and {T.shape}")
        valid = np.ones(len(T), bool) if vo_valid is None else np.asarray(vo_valid, bool)
        dt = np.maximum(np.diff(t).astype(np.float64) * 1e-9, 1e-9)
        with np.errstate(invalid="ignore"):
            speed = np.linalg.norm(T[:, :3, 3], axis=1) / dt
        moving = valid & ~(speed <= self.rest_max_vo_speed_m_s)  # a non-finite speed of a valid pair moves
        dilated = moving.copy()
        dilated[1:] |= moving[:-1]
        dilated[:-1] |= moving[1:]
        self._vo_moving = (t, dilated)
        if dilated.any():
            log.info(
                "IMU rests vetoed by the VO in %d of %d camera intervals (faster than %.3g m/s)",
                int(dilated.sum()),
                len(dilated),
                self.rest_max_vo_speed_m_s,
            )
        return int(dilated.sum())

    def rest_sample_mask(self, imu: ImuSamples) -> torch.Tensor | None:
        """[M] bool: samples that may count as rest evidence (None: no VO veto set). Samples before the
        first or after the last frame take the veto of the nearest interval."""
        if self._vo_moving is None:
            return None
        t_cam, moving = self._vo_moving
        k = np.clip(np.searchsorted(t_cam, np.asarray(imu.t_ns, dtype=np.int64), side="right") - 1, 0, len(moving) - 1)
        return torch.as_tensor(~moving[k])

    def evidence_windows(self, imu: ImuSamples) -> tuple[torch.Tensor, torch.Tensor]:
        """The denoiser's windows of this log and their evidence mask (with the VO veto), on the
        denoiser's device: what `measure` runs the network on (imu_denoiser.sequence_windows)."""
        gyro, acc = self.raw_tensors(imu)
        raw = torch.cat([gyro, acc], 1)
        if self.denoiser is not None:
            raw = raw.to(next(self.denoiser.parameters()))
        return sequence_windows(raw, self.window, self.context, self.rest_sample_mask(imu))

    def raw_tensors(self, imu: ImuSamples) -> tuple[torch.Tensor, torch.Tensor]:
        """(gyro [M, 3], accel [M, 3]) of the log in this front-end's dtype."""
        return (
            torch.as_tensor(np.asarray(imu.gyro_rad_s), dtype=self.dtype),
            torch.as_tensor(np.asarray(imu.accel_m_s2), dtype=self.dtype),
        )

    def measure(
        self,
        imu: ImuSamples,
        t_cam_ns: np.ndarray,
        bias_gyro: np.ndarray | None = None,
        bias_acc: np.ndarray | None = None,
        evidence=None,
    ) -> ImuMeasurements:
        """Measurements of every camera interval of t_cam_ns [N] (gradients reach the denoiser).

        evidence: the denoiser's per-window outputs to use instead of running it (see
        imu_denoiser.denoise_sequence; for the batchwise backward of frontend/cached.py)."""
        if imu is None or len(imu) < 2:
            raise IslamError("this sequence has no IMU log; run VO only or give a sequence with imu0")
        gyro, acc = self.raw_tensors(imu)
        raw = (gyro, acc)
        if self.denoiser is not None:
            param = next(self.denoiser.parameters())
            g, a, psd = denoise_sequence(
                self.denoiser,
                gyro.to(param),
                acc.to(param),
                self.window,
                self.context,
                smooth=self.smooth_bias,
                evidence=evidence,
                sample_mask=self.rest_sample_mask(imu),
            )
            # back to the raw samples' device (the CPU) whatever device the network runs on
            home = gyro.device
            gyro, acc, psd = (x.to(device=home, dtype=self.dtype) for x in (g, a, psd))
            gyro_psd, acc_psd = psd[:, :3], psd[:, 3:]
        else:
            gyro_psd, acc_psd = self.gyro_psd, self.acc_psd
        pre = preintegrate(
            imu.t_ns,
            gyro,
            acc,
            np.asarray(t_cam_ns, dtype=np.int64),
            bias_gyro,
            bias_acc,
            gyro_psd,
            acc_psd,
            scheme=self.scheme,
            max_gap_s=self.max_gap_s,
        )
        valid = pre.valid & self._plausible(pre) & self._samples_ok(imu, t_cam_ns)
        if not bool(valid.all()):
            log.warning("IMU: %d of %d intervals flagged as unusable", int((~valid).sum()), len(valid))
        bias_hat = None
        if self.denoiser is not None or bias_gyro is not None or bias_acc is not None:
            with torch.no_grad():
                removed = [(r - c).detach().cpu().double().numpy() for r, c in zip(raw, (gyro, acc))]
            for n, given in enumerate((bias_gyro, bias_acc)):
                if given is not None:
                    removed[n] = removed[n] + np.asarray(torch.as_tensor(given).detach().cpu().double())
            bias_hat = interval_means(imu.t_ns, np.concatenate([removed[1], removed[0]], 1), t_cam_ns)
        return ImuMeasurements(pre.dt_s, pre.dR, pre.dp, pre.dv, pre.cov, valid, pre.bias_jac, bias_hat)

    def _samples_ok(self, imu: ImuSamples, t_cam_ns: np.ndarray) -> torch.Tensor:
        """False for intervals holding a non-finite or out-of-range raw sample.

        Checked on the samples themselves: a burst of rotation can wrap around 2 pi and leave
        a harmless-looking dR.
        """
        gyro, acc = np.asarray(imu.gyro_rad_s), np.asarray(imu.accel_m_s2)
        bad = ~(np.isfinite(gyro).all(1) & np.isfinite(acc).all(1))
        with np.errstate(invalid="ignore"):
            bad |= np.linalg.norm(gyro, axis=1) > self.max_rate_rad_s
            bad |= np.linalg.norm(acc, axis=1) > self.max_accel_m_s2
        cum = np.concatenate([[0], np.cumsum(bad)])
        t_cam_ns = np.asarray(t_cam_ns, dtype=np.int64)
        # samples used by interval k: the one held at t_k (index first - 1) up to those before t_k+1
        first = np.clip(np.searchsorted(imu.t_ns, t_cam_ns[:-1], side="right") - 1, 0, len(bad))
        last = np.searchsorted(imu.t_ns, t_cam_ns[1:], side="left")
        return torch.as_tensor(cum[np.maximum(last, first + 1)] - cum[first] == 0)

    def _plausible(self, pre: Preintegrated) -> torch.Tensor:
        """Bounded rotation and velocity change per interval; finite, positive-diagonal covariance."""
        with torch.no_grad():
            angle = so3_log(pre.dR).norm(dim=-1)
            ok = angle <= self.max_rate_rad_s * pre.dt_s
            ok &= pre.dv.norm(dim=-1) <= self.max_accel_m_s2 * pre.dt_s
            ok &= pre.dp.norm(dim=-1) <= self.max_accel_m_s2 * pre.dt_s**2
            if pre.cov is not None:
                diag = torch.diagonal(pre.cov, dim1=-2, dim2=-1)
                ok &= torch.isfinite(pre.cov).flatten(1).all(1) & (diag > 0).all(1)
            return ok


def build_imu_frontend(cfg, denoiser: ImuDenoiser | None = None) -> ImuFrontend:
    """An ImuFrontend from a resolved `Config` (frontend.imu; data.max_imu_gap_s)."""
    return ImuFrontend(denoiser, cfg.frontend.imu, max_gap_s=cfg.data.max_imu_gap_s)


class StreamingDenoiser:
    """The IMU denoiser over a log that arrives as it is recorded (`run --online`): each sample's network
    evidence is computed once, on the batch run's own windows.

    The log is cut into the windows of `imu_denoiser.sequence_windows` (window W samples, each with the
    `context` samples before it; the first window's context replicates the first sample), exactly as
    `ImuFrontend.measure` cuts the same `imu_window` log. A window is evaluated (rest evidence Lam, eta and
    its samples' PSDs, one network call) as soon as its last sample has arrived, and its evidence enters a
    causal Kalman filter of the bias (`imu_denoiser.filter_bias`'s recursion, one step per window). So a
    pair of frames costs the network nothing, except the pair after which a window completes (one window
    of W + context samples, every W / rate_hz s).

    What the corrections are, against the batch run's `measure`:
    - samples of a complete window: the bias is the causal filter's estimate after that window, the PSDs
      are the window's own: equal to `denoise_sequence(..., smooth=False)` (tested) with the rest veto of
      the VO known when the window completed. The batch run (`smooth_bias`) smooths over the whole log:
      there a standstill also corrects the motion before it; online it cannot.
    - samples of the window still being recorded: the filter's prediction (the last complete window's
      bias; zero before the first), and, where `need_psd` (backend.use_covariances: the only consumer of
      the PSDs in the graph), the PSDs of a network run over the window's samples so far; otherwise the
      model's prior PSDs (what the preintegration's covariance then carries, checked for plausibility only).

    The VO's rest veto (`ImuFrontend.set_vo_motion`, same rule) is fed pair by pair (`add_vo`).
    """

    def __init__(self, frontend: ImuFrontend, imu: ImuSamples, need_psd: bool = False):
        if frontend.denoiser is None:
            raise IslamError("StreamingDenoiser needs an IMU denoiser (frontend.imu_denoiser)")
        self.model = frontend.denoiser
        self.frontend = frontend
        self.window, self.context = int(frontend.window), int(frontend.context)
        param = next(self.model.parameters())
        gyro, acc = frontend.raw_tensors(imu)
        self.t_ns = np.asarray(imu.t_ns, dtype=np.int64)
        self.raw = torch.cat([gyro, acc], 1).to(param)  # [M, 6] on the network's device
        self.need_psd = bool(need_psd)
        self._P_inv = self.model.prior_precision(self.raw.device)
        q = torch.tensor(self.model.random_walk, dtype=torch.float64, device=self.raw.device) ** 2
        self._Q = (
            torch.eye(3, dtype=torch.float64, device=self.raw.device)
            * (q * self.window / self.model.rate_hz)[:, None, None]
        )
        self._m = torch.zeros(2, 3, dtype=torch.float64, device=self.raw.device)
        self.bias: list[torch.Tensor] = []  # [2, 3] causal estimate after window w
        self.psd: list[torch.Tensor] = []  # [W, 6] PSDs of window w's samples
        self._t_cam: list[int] = []
        self._moving: list[bool] = []  # per camera interval, before dilation
        self.network_calls = 0

    def add_vo(self, t_prev_ns: int, t_now_ns: int, T_vo: np.ndarray, valid: bool) -> None:
        """The VO of the interval [t_prev, t_now] (any frame: only |t| / dt is read), for the rest veto."""
        if not self._t_cam:
            self._t_cam.append(int(t_prev_ns))
        self._t_cam.append(int(t_now_ns))
        dt = max((int(t_now_ns) - int(t_prev_ns)) * 1e-9, 1e-9)
        with np.errstate(invalid="ignore"):
            speed = float(np.linalg.norm(np.asarray(T_vo, dtype=np.float64)[:3, 3])) / dt
        self._moving.append(bool(valid) and not (speed <= self.frontend.rest_max_vo_speed_m_s))

    def _rest_mask(self, idx: np.ndarray) -> torch.Tensor:
        """[n] bool for log samples idx: may count as rest evidence (ImuFrontend.rest_sample_mask's rule on
        the intervals known so far; all True before any VO)."""
        if not self._moving:
            return torch.ones(len(idx), dtype=torch.bool, device=self.raw.device)
        moving = np.asarray(self._moving)
        dilated = moving.copy()
        dilated[1:] |= moving[:-1]
        dilated[:-1] |= moving[1:]
        k = np.clip(np.searchsorted(np.asarray(self._t_cam), self.t_ns[idx], side="right") - 1, 0, len(moving) - 1)
        return torch.as_tensor(~dilated[k], device=self.raw.device)

    def _inputs(self, w: int, end: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Network input [1, T, 6] and evidence mask [1, T] of window w over its samples before `end`."""
        lo, hi = w * self.window - self.context, min((w + 1) * self.window, end)
        idx = np.arange(lo, hi)
        x = self.raw[np.clip(idx, 0, None)]  # the first window's context replicates the first sample
        mask = torch.as_tensor(idx >= w * self.window, device=self.raw.device)
        mask[idx >= 0] &= self._rest_mask(idx[idx >= 0])
        return x[None], mask[None]

    def _advance(self, available: int) -> None:
        """Evaluate every window whose last sample is before `available` and step the filter over it."""
        n_complete = min(available, len(self.raw)) // self.window
        new = range(len(self.bias), n_complete)
        if not new:
            return
        xs, masks = zip(*(self._inputs(w, available) for w in new))
        lam, eta, _, psd = self.model.evidence(torch.cat(xs), torch.cat(masks))
        self.network_calls += 1
        for n, w in enumerate(new):
            if w:
                self._P_inv = torch.linalg.inv(torch.linalg.inv(self._P_inv) + self._Q)  # predict: P += Q
            info = self._P_inv @ self._m[..., None]
            self._P_inv = self._P_inv + lam[n]
            self._m = torch.linalg.solve(self._P_inv, info + eta[n][..., None])[..., 0]
            self.bias.append(self._m)
            self.psd.append(psd[n, self.context :])

    def corrected(self, i0: int, i1: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(gyro [n, 3], accel [n, 3], PSD [n, 6]) of log samples i0 .. i1 - 1, in the front-end's dtype, with
        every sample before i1 arrived (the class doc says what they equal)."""
        self._advance(i1)
        W = self.window
        prior_psd = torch.exp(self.model.log_prior_psd.to(self.raw.dtype))
        corr, psd = [], []
        for w in range(i0 // W, (i1 - 1) // W + 1):
            lo, hi = max(i0, w * W), min(i1, (w + 1) * W)
            if w < len(self.bias):
                bias, p = self.bias[w], self.psd[w][lo - w * W : hi - w * W]
            else:  # still being recorded: the filter's prediction
                bias = self.bias[-1] if self.bias else torch.zeros_like(self._m)
                if self.need_psd:
                    x, m = self._inputs(w, i1)
                    p = self.model.rest_logits_and_psd(x)[1][0, self.context :][lo - w * W : hi - w * W]
                    self.network_calls += 1
                else:
                    p = prior_psd.expand(hi - lo, 6)
            c = -self.model.clamp_bias(bias + self.model.offset()).reshape(1, 6).to(self.raw.dtype)
            corr.append(c.expand(hi - lo, 6))
            psd.append(p)
        out = self.raw[i0:i1] + torch.cat(corr)
        dtype, home = self.frontend.dtype, torch.device("cpu")
        psd_all = torch.cat(psd).to(device=home, dtype=dtype)
        out = out.to(device=home, dtype=dtype)
        return out[:, :3], out[:, 3:], psd_all
