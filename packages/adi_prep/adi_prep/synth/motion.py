"""Vehicle motion of the synthetic world: the true trajectory, IMU truth and the OXTS record model.

``simulate_motion(layout, n_scans, seed, config)`` drives a vehicle along a ``RoadLayout`` (right lane, IMU about
0.93 m above the road) and returns a ``MotionResult``:

- the TRUE trajectory from smooth analytic functions of time (a quintic B-spline of the centreline, a speed
  profile of septic smooth-steps, body roll in curves, pitch under acceleration, suspension sinusoids):
  positions, velocities and attitudes are exact at any time, so poses at the scans (10 Hz) and at the OXTS
  epochs (100 Hz) agree; the IMU rides ``imu_height`` above the road along the body z axis;
- IMU truth by INVERTING Groves' discrete NED mechanization (reference.md §3) epoch by epoch: a noise-free,
  bias-free strapdown INS started at the truth and fed these readings lands on the true trajectory at every
  epoch (to rounding), Earth rate, transport rate, Somigliana gravity and Coriolis included;
- 100 Hz OXTS records (the 30 KITTI fields): IMU = truth + turn-on biases (optionally a random walk) + white
  noise of the chosen grade; INS solution = truth + Gauss-Markov errors (position, velocity, attitude) with
  occasional position jumps; accuracies consistent with those errors; the synced 10 Hz records are the 100 Hz
  samples nearest each scan, as in real KITTI.

Conventions (read these before feeding the records to a mechanization):

- Times are int64 ns since the Unix epoch (UTC); the true sample instant of a 100 Hz record IS its stamp
  (jitter, holes and repeats are in the sampling, not noise on the stamps).
- The IMU fields of record k (ax..az, wx..wz, KITTI body axes x fwd, y left, z up) are the specific force and
  angular rate AVERAGED over the interval (t_{k-1}, t_k] that ends at record k: the mechanization step from record
  k-1 to record k uses record k's IMU fields with tau = t_k - t_{k-1}. The first record covers the nominal step
  before it. A repeated stamp is a duplicated record (same data): skip steps with tau = 0.
- World = local ENU tangent plane at the first scan's true IMU position; IMU body axes are KITTI's. The layout
  (and the scene built on it) lives in the ENU frame at the layout's reference point: place sensors in the scene
  with ``T_layout_world @ T_world_imu_scan[i] @ inv(T_velo_imu)``; ``poses_at(ns)`` gives true poses at any
  instant (e.g. per Velodyne firing within a sweep).
- A hole in the 100 Hz stream: the record after it averages the IMU over the whole gap, so velocity and attitude
  still land on the truth; the trapezoidal position update errs by about tau^3 * jerk / 12 (mm for 0.3 s).
- Heights are ellipsoidal (pymap3d, WGS-84), gravity from reference.md §3 at that height.
- vl follows the sign seen on the real KITTI records (shared samples, drive 0001): vl = ve sin(yaw) - vn cos(yaw),
  i.e. positive to the RIGHT despite the devkit's "leftward" wording; vf = ve cos(yaw) + vn sin(yaw).
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field

import numpy as np
import pymap3d
from scipy.interpolate import make_interp_spline
from scipy.signal import lfilter

from adi_prep.navigation.earth import earth_rate_ned, gravity_ned, skew, transport_rate_ned
from adi_prep.navigation.frames import (
    D_FLU_FRD,
    T_NED_ENU,
    C_ecef_enu,
    kitti_euler_from_C_b_n,
    rot_x,
    rot_y,
    rot_z,
)
from adi_prep.readers.oxts import OXTS_DTYPE
from adi_prep.synth.layout import RoadLayout

NS = 1_000_000_000
#: 2011-09-26 13:02:25 UTC (the real drive 0001 starts at 13:02:25.96), ns since the Unix epoch.
KITTI_START_NS = int(_dt.datetime(2011, 9, 26, 13, 2, 25, tzinfo=_dt.timezone.utc).timestamp()) * NS
G0 = 9.80665  # standard gravity, for micro-g units only


class MotionError(ValueError):
    """The motion cannot be simulated as configured (e.g. the road is too short for the drive)."""


# --------------------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImuGrade:
    """IMU error budget: white-noise PSDs, turn-on bias SDs (per axis) and bias random-walk PSDs."""

    name: str
    accel_noise_psd: float  # m^2/s^3  (per-epoch SD = sqrt(psd / tau))
    gyro_noise_psd: float  # rad^2/s
    accel_bias_sd: float  # m/s^2
    gyro_bias_sd: float  # rad/s
    accel_bias_walk_psd: float  # m^2/s^5 (used when MotionConfig.bias_random_walk)
    gyro_bias_walk_psd: float  # rad^2/s^3


_DEG_PER_H = np.pi / 180.0 / 3600.0
#: Groves' tactical-grade example (reference.md §3): 1000 ug, 10 deg/h, 200 ug/sqrt(Hz), 0.02 deg/sqrt(h).
TACTICAL = ImuGrade("tactical", 3.85e-6, 3.38e-11, 1000e-6 * G0, 10.0 * _DEG_PER_H, 1e-7, 2e-12)
#: Assumed values for the OXTS RT3003's IMU, better than tactical on every term (loosely after its datasheet:
#: bias stability of the order of 2 deg/h; these numbers are assumptions, not a specification).
OXTS_RT3003 = ImuGrade(
    "oxts", (50e-6 * G0) ** 2, (0.01 * np.pi / 180.0 / 60.0) ** 2, 100e-6 * G0, 2.0 * _DEG_PER_H, 1e-9, 1e-14
)
PERFECT = ImuGrade("perfect", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
IMU_GRADES: dict[str, ImuGrade] = {g.name: g for g in (TACTICAL, OXTS_RT3003, PERFECT)}


@dataclass(frozen=True)
class SpeedProfile:
    """Speed along the centreline: optional stationary start, then holds joined by smooth (septic) ramps."""

    v_min: float = 8.0  # m/s
    v_max: float = 12.0
    max_accel: float = 1.0  # peak |dv/dt| of a ramp (m/s^2)
    hold_range_s: tuple[float, float] = (5.0, 15.0)
    stationary_s: float = 0.0  # standing still for this long after the first 100 Hz epoch


@dataclass(frozen=True)
class Suspension:
    """Body motion on top of the road attitude: roll in curves, pitch under acceleration, speed-scaled sinusoids.

    roll = k_roll a_lat (outward lean: left side up in a left turn, a_lat = v^2 kappa), pitch = -k_pitch dv/dt
    (nose up when accelerating), plus sums of sinusoids scaled by v / v_ref; all zero when standing still.
    """

    enabled: bool = True
    roll_per_lat_accel_deg: float = 0.4  # deg per m/s^2 (passenger cars: about 3-6 deg/g)
    pitch_per_accel_deg: float = 0.15  # deg per m/s^2
    roll_deg: float = 0.08  # amplitude of each component
    pitch_deg: float = 0.08
    heave_m: float = 0.002
    freq_range_hz: tuple[float, float] = (0.7, 2.0)
    n_components: int = 3
    v_ref: float = 10.0  # amplitudes are scaled by v / v_ref
    # body vibration (wheels, road texture) above the 5 Hz Nyquist rate of the 10 Hz synced records: sinusoids in
    # roll, pitch, yaw (deg, each component) about the IMU and in heave (m), scaled by v / v_ref like the
    # suspension. Sized so that the synced records' sampling residual while moving
    # (navigation.noise.sampling_residuals) is the real KITTI records' (docs/navigation_noise.md)
    vibration_deg: tuple[float, float, float] = (0.012, 0.015, 0.006)
    vibration_heave_m: float = 3e-5
    vibration_freq_range_hz: tuple[float, float] = (3.0, 15.0)
    vibration_components: int = 4


@dataclass(frozen=True)
class OxtsErrorModel:
    """Errors of the OXTS INS solution: first-order Gauss-Markov processes plus occasional position jumps."""

    enabled: bool = True
    pos_sigma_h: float = 0.03  # m, north and east (each)
    pos_sigma_v: float = 0.05  # m, down
    pos_tau_s: float = 40.0
    vel_sigma: float = 0.01  # m/s per axis
    vel_tau_s: float = 10.0
    att_sigma_deg: tuple[float, float, float] = (0.03, 0.03, 0.05)  # roll, pitch, yaw
    att_tau_s: float = 30.0
    jump_rate_hz: float = 1.0 / 120.0  # Poisson rate of position jumps
    jump_range_m: tuple[float, float] = (0.05, 0.15)  # horizontal step size; the vertical step is half that scale
    quality_variation: float = 0.15  # log-SD of the slowly varying accuracy factor
    quality_tau_s: float = 60.0
    numsats_range: tuple[int, int] = (8, 12)
    # GPS outages: (start, duration) in s after the first record. Inside one the INS dead-reckons: its position
    # error drifts (random drift velocity and acceleration), the accuracies grow to match, posmode/velmode drop to
    # outage_gps_mode and numsats to outage_numsats; after it the error decays back with outage_recover_s.
    outages_s: tuple[tuple[float, float], ...] = ()
    outage_drift_vel: float = 0.02  # m/s, SD per axis
    outage_drift_acc: float = 0.002  # m/s^2, SD per axis
    outage_recover_s: float = 3.0
    outage_navstat: int = 4  # an RT3003 stays 'locked' (4) while coasting; set another value to flag it
    outage_gps_mode: int = 0
    outage_numsats: int = 2


@dataclass(frozen=True)
class TimingModel:
    """Sampling of the 100 Hz OXTS and the 10 Hz scans: jitter, holes (dropped runs) and repeated records."""

    imu_jitter_s: float = 2e-4  # SD of each 100 Hz instant around the nominal grid (clipped to 30 % of a step)
    scan_jitter_s: float = 5e-4
    hole_rate_hz: float = 0.0  # Poisson rate of holes
    hole_len_samples: tuple[int, int] = (2, 30)
    repeat_rate_hz: float = 0.0  # Poisson rate of duplicated records
    lead_s: float = 0.5  # 100 Hz data before the first scan (plus the phase below)
    scan_phase_s: float | None = None  # scan instants' offset from the 100 Hz grid; None = uniform in one step
    tail_s: float = 0.5  # and after the last


@dataclass(frozen=True)
class MotionConfig:
    """Everything ``simulate_motion`` needs besides the layout, the scan count and the seed."""

    scan_rate_hz: float = 10.0  # (the real 2011_09_26 Velodyne period is 103.15 ms: 9.695 Hz)
    imu_rate_hz: float = 100.0
    start_time_ns: int = KITTI_START_NS  # time of the first 100 Hz epoch
    s_start: float = 5.0  # centreline station at the first epoch (m)
    lane_offset: float | None = None  # lateral offset d (+ left); None = right lane, -lane_width / 2
    imu_height: float = 0.93  # IMU above the road surface (m), along the body z axis
    camber: float = 0.01  # carriageway cross slope down towards the curbs (the scene's SceneConfig.camber)
    imu_grade: str = "tactical"  # key of IMU_GRADES
    bias_random_walk: bool = False  # biases drift as random walks from their turn-on values
    speed: SpeedProfile = field(default_factory=SpeedProfile)
    suspension: Suspension = field(default_factory=Suspension)
    oxts: OxtsErrorModel = field(default_factory=OxtsErrorModel)
    timing: TimingModel = field(default_factory=TimingModel)
    navstat: int = 4
    gps_mode: int = 6  # posmode = velmode = orimode, as on the real 2011_09_26 records


# --------------------------------------------------------------------------------------------------------------
# Smooth functions of time
# --------------------------------------------------------------------------------------------------------------


def _smoothstep7(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Septic smooth-step S(x) = 35x^4 - 84x^5 + 70x^6 - 20x^7 on [0, 1] (flat 1st-3rd derivatives at both ends).

    Returns S, S', S'' and the integral of S from 0 (x beyond 1 continues with S = 1), all clipped outside [0, 1].
    """
    xc = np.clip(x, 0.0, 1.0)
    inside = (x > 0.0) & (x < 1.0)
    S = xc**4 * (35.0 - 84.0 * xc + 70.0 * xc**2 - 20.0 * xc**3)
    dS = np.where(inside, 140.0 * xc**3 * (1.0 - xc) ** 3, 0.0)
    d2S = np.where(inside, 420.0 * xc**2 * (1.0 - xc) ** 2 * (1.0 - 2.0 * xc), 0.0)
    I_in = xc**5 * (7.0 - 14.0 * xc + 10.0 * xc**2 - 2.5 * xc**3)
    I = I_in + np.maximum(x - 1.0, 0.0)
    return S, dS, d2S, I


#: Peak slope of the septic smooth-step, S'(1/2) = 140/64.
_PEAK_SLOPE = 140.0 / 64.0


@dataclass(frozen=True)
class SpeedRamps:
    """v(t) = v0 + sum_i dv_i S((t - t0_i) / T_i) (septic smooth-steps: C3 speed), exact integral and derivatives."""

    v0: float
    t0: np.ndarray
    T: np.ndarray
    dv: np.ndarray

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Distance since t = 0, speed, acceleration and jerk at times t (s)."""
        t = np.asarray(t, dtype=np.float64)
        dist = self.v0 * t
        v = np.full_like(t, self.v0)
        a = np.zeros_like(t)
        j = np.zeros_like(t)
        for t0, T, dv in zip(self.t0, self.T, self.dv, strict=True):
            S, dS, d2S, I = _smoothstep7((t - t0) / T)
            dist = dist + dv * T * (I - _smoothstep7(np.asarray(-t0 / T))[3])
            v = v + dv * S
            a = a + dv / T * dS
            j = j + dv / T**2 * d2S
        return dist, v, a, j


def make_speed_ramps(profile: SpeedProfile, duration_s: float, rng: np.random.Generator) -> SpeedRamps:
    """Random holds between v_min and v_max joined by septic ramps whose peak acceleration is max_accel."""
    t = profile.stationary_s
    v = float(rng.uniform(profile.v_min, profile.v_max))
    t0s, Ts, dvs = [], [], []
    if profile.stationary_s > 0.0:
        v0 = 0.0
        T = max(_PEAK_SLOPE * v / profile.max_accel, 1.0)
        t0s.append(t)
        Ts.append(T)
        dvs.append(v)
        t += T
    else:
        v0 = v
    while t < duration_s:
        t += float(rng.uniform(*profile.hold_range_s))
        v_new = float(rng.uniform(profile.v_min, profile.v_max))
        T = max(_PEAK_SLOPE * abs(v_new - v) / profile.max_accel, 1.0)
        t0s.append(t)
        Ts.append(T)
        dvs.append(v_new - v)
        v = v_new
        t += T
    return SpeedRamps(v0, np.asarray(t0s), np.asarray(Ts), np.asarray(dvs))


@dataclass(frozen=True)
class VehicleTrajectory:
    """True IMU motion in the layout frame (ENU at the layout's reference point), exact at any time t (s)."""

    centreline: object  # scipy BSpline, s -> (x, y, z), degree 5
    s_start: float
    s_max: float
    ramps: SpeedRamps
    lane_offset: float
    imu_height: float
    susp_amp: np.ndarray  # (3, n): roll (rad), pitch (rad), heave (m) amplitudes
    susp_freq: np.ndarray  # (3, n) Hz
    susp_phase: np.ndarray  # (3, n) rad
    susp_v_ref: float
    vib_amp: np.ndarray = field(default_factory=lambda: np.zeros((4, 0)))  # (4, m) roll, pitch, yaw (rad), heave (m)
    vib_freq: np.ndarray = field(default_factory=lambda: np.zeros((4, 0)))  # (4, m) Hz
    vib_phase: np.ndarray = field(default_factory=lambda: np.zeros((4, 0)))  # (4, m) rad
    roll_gain: float = 0.0  # rad per m/s^2 of lateral acceleration
    camber: float = 0.0  # cross slope: the road at offset d lies camber |d| below the centreline
    pitch_gain: float = 0.0  # rad per m/s^2 of longitudinal acceleration

    def station(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline station s(t) (m), ds/dt and d2s/dt2."""
        dist, v, a, _ = self.ramps.evaluate(t)
        return self.s_start + dist, v, a

    def _suspension(self, t: np.ndarray, v: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(3, K) roll, pitch, heave offsets and their time derivatives, scaled by v / v_ref."""
        w = 2.0 * np.pi * self.susp_freq[:, :, None]
        arg = w * t[None, None, :] + self.susp_phase[:, :, None]
        base = np.sum(self.susp_amp[:, :, None] * np.sin(arg), axis=1)
        dbase = np.sum(self.susp_amp[:, :, None] * w * np.cos(arg), axis=1)
        g, dg = v / self.susp_v_ref, a / self.susp_v_ref
        return g * base, dg * base + g * dbase

    def _vibration(self, t: np.ndarray, v: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(4, K) roll, pitch, yaw, heave vibration and their time derivatives, scaled by v / v_ref."""
        if self.vib_amp.shape[1] == 0:
            z = np.zeros((4, t.shape[0]))
            return z, z
        w = 2.0 * np.pi * self.vib_freq[:, :, None]
        arg = w * t[None, None, :] + self.vib_phase[:, :, None]
        base = np.sum(self.vib_amp[:, :, None] * np.sin(arg), axis=1)
        dbase = np.sum(self.vib_amp[:, :, None] * w * np.cos(arg), axis=1)
        g, dg = v / self.susp_v_ref, a / self.susp_v_ref
        return g * base, dg * base + g * dbase

    def evaluate(self, t: np.ndarray) -> dict[str, np.ndarray]:
        """Position p (K,3), velocity v (K,3), R_layout<-body (K,3,3), body rate w_b (K,3) and KITTI Euler angles."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        dist, sd, sdd, sddd = self.ramps.evaluate(t)
        s = self.s_start + dist
        if np.any(s < 0.0) or np.any(s > self.s_max):
            hint = (
                "raise MotionConfig.s_start (the first 100 Hz record's IMU covers the step before it)"
                if s.min() < 0.0
                else "use a longer layout or fewer scans"
            )
            raise MotionError(
                f"the drive needs centreline stations {s.min():.1f}..{s.max():.1f} m but the road "
                f"spans 0..{self.s_max:.1f} m: {hint}"
            )
        c1 = self.centreline(s, 1)
        c2 = self.centreline(s, 2)
        c3 = self.centreline(s, 3)
        hor2 = c1[:, 0] ** 2 + c1[:, 1] ** 2
        hor = np.sqrt(hor2)
        yaw = np.arctan2(c1[:, 1], c1[:, 0])
        yaw_s = (c1[:, 0] * c2[:, 1] - c1[:, 1] * c2[:, 0]) / hor2
        # road pitch = -atan(dz / dhorizontal) (KITTI: pitch + = front down)
        hor_s = (c1[:, 0] * c2[:, 0] + c1[:, 1] * c2[:, 1]) / hor
        pitch_r = -np.arctan2(c1[:, 2], hor)
        pitch_r_s = -(hor * c2[:, 2] - c1[:, 2] * hor_s) / (hor2 + c1[:, 2] ** 2)
        # curvature derivative d(kappa)/ds, kappa = yaw_s = (x'y'' - y'x'') / (x'^2 + y'^2)
        kappa_s = (c1[:, 0] * c3[:, 1] - c1[:, 1] * c3[:, 0]) / hor2 - yaw_s * 2.0 * hor_s * hor / hor2
        a_lat = sd**2 * yaw_s
        a_lat_d = 2.0 * sd * sdd * yaw_s + sd**3 * kappa_s
        dsus, dsus_dt = self._suspension(t, sd, sdd)
        # on a cambered lane the body sits on the cross slope: right lane (d < 0) -> left side up (roll > 0)
        roll_c = -np.sign(self.lane_offset) * np.arctan(self.camber)
        vib, vib_dt = self._vibration(t, sd, sdd)
        # suspension attitude (rotates the IMU about the road contact: the lever), then the vibration about the IMU
        roll_s = roll_c + self.roll_gain * a_lat + dsus[0]
        pitch_s = pitch_r - self.pitch_gain * sdd + dsus[1]
        heave = dsus[2] + vib[3]
        roll_sd = self.roll_gain * a_lat_d + dsus_dt[0]
        pitch_sd = pitch_r_s * sd - self.pitch_gain * sddd + dsus_dt[1]
        yaw_sd = yaw_s * sd
        R_s = rot_z(yaw) @ rot_y(pitch_s) @ rot_x(roll_s)
        w_s = _zyx_body_rates(roll_s, pitch_s, roll_sd, pitch_sd, yaw_sd)
        roll, pitch, yaw_b = roll_s + vib[0], pitch_s + vib[1], yaw + vib[2]
        R = rot_z(yaw_b) @ rot_y(pitch) @ rot_x(roll)
        w_b = _zyx_body_rates(roll, pitch, roll_sd + vib_dt[0], pitch_sd + vib_dt[1], yaw_sd + vib_dt[2])
        up = self.imu_height + heave
        lever = np.stack([np.zeros_like(up), np.zeros_like(up), up], -1)  # suspension body frame
        left = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], -1)
        dleft = np.stack([-np.cos(yaw), -np.sin(yaw), np.zeros_like(yaw)], -1)
        p = self.centreline(s) + self.lane_offset * left + np.einsum("kij,kj->ki", R_s, lever)
        p[:, 2] -= self.camber * abs(self.lane_offset)
        dlever = np.cross(w_s, lever)
        dlever[:, 2] += dsus_dt[2] + vib_dt[3]
        v = c1 * sd[:, None] + self.lane_offset * yaw_sd[:, None] * dleft + np.einsum("kij,kj->ki", R_s, dlever)
        return {"p": p, "v": v, "R": R, "w_b": w_b, "roll": roll, "pitch": pitch, "yaw": yaw_b, "s": s, "speed": sd}


def _zyx_body_rates(
    roll: np.ndarray, pitch: np.ndarray, roll_d: np.ndarray, pitch_d: np.ndarray, yaw_d: np.ndarray
) -> np.ndarray:
    """Body rates (K, 3) of R = Rz(yaw) Ry(pitch) Rx(roll) from the Euler rates (ZYX kinematics)."""
    sr, cr, sp, cp = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
    return np.stack([roll_d - yaw_d * sp, pitch_d * cr + yaw_d * cp * sr, -pitch_d * sr + yaw_d * cp * cr], -1)


def make_trajectory(
    layout: RoadLayout, config: MotionConfig, duration_s: float, rng: np.random.Generator
) -> VehicleTrajectory:
    """The vehicle's smooth true trajectory on ``layout`` (random speed profile and suspension from ``rng``)."""
    pts = np.column_stack([layout.xy, layout.z])
    spline = make_interp_spline(layout.s, pts, k=5)
    ramps = make_speed_ramps(config.speed, duration_s, rng)
    sus = config.suspension
    n = max(int(sus.n_components), 1)
    amp = np.array([[np.radians(sus.roll_deg)] * n, [np.radians(sus.pitch_deg)] * n, [sus.heave_m] * n])
    amp = amp * rng.uniform(0.5, 1.0, size=(3, n))
    freq = rng.uniform(*sus.freq_range_hz, size=(3, n))
    phase = rng.uniform(0.0, 2.0 * np.pi, size=(3, n))
    # vibration, drawn after the suspension (a seed keeps the suspension it had before vibration existed)
    nv = max(int(sus.vibration_components), 0)
    vr, vp, vy = (np.radians(x) for x in sus.vibration_deg)
    v_amp = np.array([[vr] * nv, [vp] * nv, [vy] * nv, [sus.vibration_heave_m] * nv]) * rng.uniform(0.5, 1.0, (4, nv))
    v_freq = rng.uniform(*sus.vibration_freq_range_hz, size=(4, nv))
    v_phase = rng.uniform(0.0, 2.0 * np.pi, size=(4, nv))
    on = 1.0 if sus.enabled else 0.0
    d = -0.5 * layout.config.lane_width if config.lane_offset is None else float(config.lane_offset)
    return VehicleTrajectory(
        spline,
        config.s_start,
        float(layout.s[-1]),
        ramps,
        d,
        config.imu_height,
        amp * on,
        freq,
        phase,
        sus.v_ref,
        v_amp * on,
        v_freq,
        v_phase,
        roll_gain=on * np.radians(sus.roll_per_lat_accel_deg),
        pitch_gain=on * np.radians(sus.pitch_per_accel_deg),
        camber=config.camber,
    )


# --------------------------------------------------------------------------------------------------------------
# IMU truth: the inverse of Groves' discrete NED mechanization
# --------------------------------------------------------------------------------------------------------------


def rotation_vector(C: np.ndarray) -> np.ndarray:
    """Rotation vector alpha with Rodrigues(alpha) = C for (..., 3, 3) rotations (|alpha| < pi), small-angle safe."""
    C = np.asarray(C, dtype=np.float64)
    v = 0.5 * np.stack([C[..., 2, 1] - C[..., 1, 2], C[..., 0, 2] - C[..., 2, 0], C[..., 1, 0] - C[..., 0, 1]], -1)
    sin_t = np.linalg.norm(v, axis=-1)
    cos_t = 0.5 * (np.trace(C, axis1=-2, axis2=-1) - 1.0)
    theta = np.arctan2(sin_t, cos_t)
    small = sin_t < 1e-6
    scale = np.where(small, 1.0 + theta**2 / 6.0, theta / np.where(small, 1.0, sin_t))
    return v * scale[..., None]


def _rodrigues_coeffs(mag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(1 - cos m)/m^2 and (1 - sin m / m)/m^2 with Taylor series below 1e-3 rad (reference.md §3)."""
    small = mag < 1e-3
    m = np.where(small, 1.0, mag)
    m2 = mag**2
    c1 = np.where(small, 0.5 - m2 / 24.0 + m2**2 / 720.0, (1.0 - np.cos(m)) / m**2)
    c2 = np.where(small, 1.0 / 6.0 - m2 / 120.0 + m2**2 / 5040.0, (1.0 - np.sin(m) / m) / m**2)
    return c1, c2


def imu_from_trajectory(
    tau: np.ndarray, L: np.ndarray, h: np.ndarray, v_ned: np.ndarray, C_b_n: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Epoch-averaged FRD specific force and angular rate (K-1, 3) that carry the NED mechanization along a path.

    Inputs at K epochs: latitude L (rad), height h (m), NED velocity, C_b^n (FRD body -> NED); tau (K-1,) the
    epoch lengths. Inverts reference.md §3 step by step: attitude update (Rodrigues, Earth rate at the old
    latitude, mean of old and new transport rate) -> alpha = w_ib^b tau; velocity update (gravity and Coriolis
    at the old epoch) -> f^n; f^b = C_bar^-1 f^n with the epoch-averaged attitude C_bar.
    """
    tau = np.asarray(tau, dtype=np.float64)
    w_ie = earth_rate_ned(L[:-1])
    w_en = transport_rate_ned(L, h, v_ned)
    w_en_old, w_en_new = w_en[:-1], w_en[1:]
    C_old, C_new = C_b_n[:-1], C_b_n[1:]
    eye = np.eye(3)
    # attitude: C_new = (I - [(w_ie + (w_en_old + w_en_new)/2) x] tau) C_old C_new_old
    M = eye - skew(w_ie + 0.5 * (w_en_old + w_en_new)) * tau[:, None, None]
    C_new_old = np.swapaxes(C_old, -1, -2) @ np.linalg.solve(M, C_new)
    alpha = rotation_vector(C_new_old)
    w_ib_b = alpha / tau[:, None]
    # velocity: v_new = v_old + tau (f^n + g(L_old, h_old) - [(w_en_old + 2 w_ie) x] v_old)
    v_old, v_new = v_ned[:-1], v_ned[1:]
    coriolis = np.cross(w_en_old + 2.0 * w_ie, v_old)
    f_n = (v_new - v_old) / tau[:, None] - gravity_ned(L[:-1], h[:-1]) + coriolis
    A = skew(alpha)
    c1, c2 = _rodrigues_coeffs(np.linalg.norm(alpha, axis=-1))
    C_bar = C_old @ (eye + c1[:, None, None] * A + c2[:, None, None] * (A @ A))
    C_bar = C_bar - 0.5 * (skew(w_en_old + w_ie) @ C_old) * tau[:, None, None]
    f_ib_b = np.linalg.solve(C_bar, f_n[..., None])[..., 0]
    return f_ib_b, w_ib_b


# --------------------------------------------------------------------------------------------------------------
# Geodetic truth
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GeodeticTruth:
    """Truth at a set of instants: geodetic position, NED velocity, Groves' C_b^n, KITTI Euler angles."""

    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt: np.ndarray
    v_ned: np.ndarray  # (K, 3)
    C_b_n: np.ndarray  # (K, 3, 3), FRD body -> local NED
    euler: np.ndarray  # (K, 3) roll, pitch, yaw (KITTI, local ENU)
    p_layout: np.ndarray  # (K, 3)
    R_layout_body: np.ndarray  # (K, 3, 3), KITTI body -> layout ENU


def geodetic_truth(traj: VehicleTrajectory, t: np.ndarray, lat0: float, lon0: float, alt0: float) -> GeodeticTruth:
    """Evaluate ``traj`` at times t (s) and express it in geodetic/NED terms at each point (exact frame changes)."""
    ev = traj.evaluate(t)
    p = ev["p"]
    lat, lon, alt = pymap3d.enu2geodetic(p[:, 0], p[:, 1], p[:, 2], lat0, lon0, alt0, deg=True)
    lat, lon, alt = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in (lat, lon, alt))
    C0 = C_ecef_enu(np.radians(lat0), np.radians(lon0))  # layout ENU -> ECEF
    C_enu_layout = np.swapaxes(C_ecef_enu(np.radians(lat), np.radians(lon)), -1, -2) @ C0  # layout -> local ENU
    v_ned = np.einsum("ij,kjl,kl->ki", T_NED_ENU, C_enu_layout, ev["v"])
    C_b_n = T_NED_ENU @ C_enu_layout @ ev["R"] @ D_FLU_FRD
    roll, pitch, yaw = kitti_euler_from_C_b_n(C_b_n)
    return GeodeticTruth(lat, lon, alt, v_ned, C_b_n, np.stack([roll, pitch, yaw], -1), p, ev["R"])


# --------------------------------------------------------------------------------------------------------------
# Random processes
# --------------------------------------------------------------------------------------------------------------


def gauss_markov(
    n: int, dt: float, sigma: np.ndarray, tau_s: float, rng: np.random.Generator, kicks: np.ndarray | None = None
) -> np.ndarray:
    """(n, D) first-order Gauss-Markov samples on a uniform grid, stationary from the start (exact AR(1)).

    x_k = phi x_{k-1} + sigma sqrt(1 - phi^2) w_k, phi = exp(-dt / tau): the exact discretisation of
    dx/dt = -x / tau + white noise (the Gauss-Markov model of reference.md §3's -I/tau blocks);
    ``kicks`` (n, D) are added to the driving term (a step in the state that then decays with tau).
    """
    sigma = np.atleast_1d(np.asarray(sigma, dtype=np.float64))
    phi = float(np.exp(-dt / tau_s))
    w = rng.standard_normal((n, sigma.size))
    drive = w * sigma * np.sqrt(1.0 - phi**2)
    drive[0] = w[0] * sigma
    if kicks is not None:
        drive = drive + kicks
    return lfilter([1.0], [1.0, -phi], drive, axis=0)


def _interp_rows(t: np.ndarray, grid_t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of (G, D) grid values at times t, column by column."""
    return np.stack([np.interp(t, grid_t, values[:, j]) for j in range(values.shape[1])], -1)


def imu_measurements(
    grade: ImuGrade,
    f_true: np.ndarray,
    w_true: np.ndarray,
    tau: np.ndarray,
    random_walk: bool,
    rng_bias: np.random.Generator,
    rng_noise: np.random.Generator,
) -> tuple[np.ndarray, ...]:
    """Truth + bias + white noise per epoch (any body axes): (ba0, bg0, ba (K,3), bg (K,3), accel, gyro).

    Turn-on biases ~ N(0, bias_sd^2) per axis; optional random walks with increments of variance psd * tau;
    white noise of the epoch average has SD sqrt(psd / tau) (reference.md §3's PSDs).
    """
    k = tau.shape[0]
    ba0 = rng_bias.standard_normal(3) * grade.accel_bias_sd
    bg0 = rng_bias.standard_normal(3) * grade.gyro_bias_sd
    wa, wg = rng_bias.standard_normal((k, 3)), rng_bias.standard_normal((k, 3))
    if random_walk:
        ba = ba0 + np.cumsum(wa * np.sqrt(grade.accel_bias_walk_psd * tau)[:, None], axis=0)
        bg = bg0 + np.cumsum(wg * np.sqrt(grade.gyro_bias_walk_psd * tau)[:, None], axis=0)
    else:
        ba, bg = np.broadcast_to(ba0, (k, 3)).copy(), np.broadcast_to(bg0, (k, 3)).copy()
    na = rng_noise.standard_normal((k, 3)) * np.sqrt(grade.accel_noise_psd / tau)[:, None]
    ng = rng_noise.standard_normal((k, 3)) * np.sqrt(grade.gyro_noise_psd / tau)[:, None]
    return ba0, bg0, ba, bg, f_true + ba + na, w_true + bg + ng


@dataclass(frozen=True)
class InsErrors:
    """OXTS INS solution errors at the epochs: position/velocity (NED), attitude (roll, pitch, yaw), quality."""

    pos_ned: np.ndarray  # (K, 3) m
    vel_ned: np.ndarray  # (K, 3) m/s
    att: np.ndarray  # (K, 3) rad
    quality: np.ndarray  # (K,) accuracy factor around 1 (scales the position/velocity errors and accuracies)
    numsats: np.ndarray  # (K,)
    jump_times_s: np.ndarray  # (J,)
    jump_steps_ned: np.ndarray  # (J, 3)
    outage: np.ndarray  # (K,) bool, inside a GPS outage
    pos_acc_extra: np.ndarray  # (K, 3) 1-sigma of the outage drift, added in quadrature to the accuracies
    vel_acc_extra: np.ndarray  # (K, 3)


def outage_drift(ox: OxtsErrorModel, t: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Dead-reckoning drift during GPS outages: (pos (K,3), vel (K,3), inside (K,), pos 1-sigma, vel 1-sigma).

    Inside [ta, tb]: dp = v0 dt + a0 dt^2 / 2 (v0, a0 ~ N(0, SD^2) per axis), dv = v0 + a0 dt; afterwards both
    decay as exp(-(t - tb) / outage_recover_s) (dv stays the derivative of dp).
    """
    k = t.shape[0]
    pos, vel = np.zeros((k, 3)), np.zeros((k, 3))
    pos_sd, vel_sd = np.zeros((k, 3)), np.zeros((k, 3))
    inside = np.zeros(k, dtype=bool)
    for ta, dur in ox.outages_s:
        tb = ta + dur
        v0 = rng.standard_normal(3) * ox.outage_drift_vel
        a0 = rng.standard_normal(3) * ox.outage_drift_acc
        dt = np.clip(t - ta, 0.0, dur)[:, None]
        decay = np.where(t > tb, np.exp(-np.maximum(t - tb, 0.0) / ox.outage_recover_s), 1.0)[:, None]
        on = (t >= ta)[:, None]
        p = (v0 * dt + 0.5 * a0 * dt**2) * on
        v = (v0 + a0 * dt) * on
        pb = v0 * dur + 0.5 * a0 * dur**2
        after = (t > tb)[:, None]
        pos += np.where(after, pb * decay, p)
        vel += np.where(after, -pb / ox.outage_recover_s * decay, v)
        sd_p = np.hypot(ox.outage_drift_vel * dt, 0.5 * ox.outage_drift_acc * dt**2) * decay * on
        sd_v = np.hypot(ox.outage_drift_vel, ox.outage_drift_acc * dt) * decay * on
        pos_sd = np.hypot(pos_sd, np.broadcast_to(sd_p, (k, 3)))
        vel_sd = np.hypot(vel_sd, np.broadcast_to(sd_v, (k, 3)))
        inside |= (t >= ta) & (t <= tb)
    return pos, vel, inside, pos_sd, vel_sd


def ins_errors(
    ox: OxtsErrorModel,
    t: np.ndarray,
    rate_hz: float,
    rng: np.random.Generator,
    rng_jump: np.random.Generator,
    rng_outage: np.random.Generator | None = None,
) -> InsErrors:
    """Gauss-Markov errors and Poisson position jumps on a uniform grid, interpolated to the epochs t (s)."""
    grid_dt = 1.0 / rate_hz
    grid_t = np.arange(t[0] - grid_dt, t[-1] + 2.0 * grid_dt, grid_dt)
    g_n = grid_t.shape[0]
    kicks = np.zeros((g_n, 3))
    n_jump = rng_jump.poisson(ox.jump_rate_hz * (grid_t[-1] - grid_t[0])) if ox.enabled else 0
    j_idx = np.sort(rng_jump.integers(1, g_n, size=n_jump))
    mag = rng_jump.uniform(*ox.jump_range_m, size=n_jump)
    ang = rng_jump.uniform(0.0, 2.0 * np.pi, size=n_jump)
    steps = np.stack([mag * np.cos(ang), mag * np.sin(ang), 0.5 * mag * rng_jump.uniform(-1.0, 1.0, n_jump)], -1)
    np.add.at(kicks, j_idx, steps)
    pos_sig = np.array([ox.pos_sigma_h, ox.pos_sigma_h, ox.pos_sigma_v])
    att_sig = np.radians(np.asarray(ox.att_sigma_deg, dtype=np.float64))
    quality = np.exp(gauss_markov(g_n, grid_dt, np.array([ox.quality_variation]), ox.quality_tau_s, rng))
    pos_e = gauss_markov(g_n, grid_dt, pos_sig, ox.pos_tau_s, rng) * quality
    pos_e = pos_e + gauss_markov(g_n, grid_dt, np.zeros(3), ox.pos_tau_s, rng, kicks=kicks)
    vel_e = gauss_markov(g_n, grid_dt, np.full(3, ox.vel_sigma), ox.vel_tau_s, rng) * quality
    att_e = gauss_markov(g_n, grid_dt, att_sig, ox.att_tau_s, rng)
    sats = gauss_markov(g_n, grid_dt, np.array([1.0]), 120.0, rng)[:, 0]
    if not ox.enabled:
        pos_e, vel_e, att_e = np.zeros_like(pos_e), np.zeros_like(vel_e), np.zeros_like(att_e)
    lo, hi = ox.numsats_range
    numsats = np.clip(np.round(0.5 * (lo + hi) + 0.5 * (hi - lo) * np.interp(t, grid_t, sats) / 1.5), lo, hi)
    pos_k, vel_k, att_k = (_interp_rows(t, grid_t, x) for x in (pos_e, vel_e, att_e))
    d_pos, d_vel, inside, sd_p, sd_v = outage_drift(ox, t - t[0], rng_outage or np.random.default_rng(0))
    if not ox.enabled:
        d_pos, d_vel = np.zeros_like(d_pos), np.zeros_like(d_vel)
    numsats = np.where(inside, ox.outage_numsats, numsats)
    return InsErrors(
        pos_k + d_pos,
        vel_k + d_vel,
        att_k,
        np.interp(t, grid_t, quality[:, 0]),
        numsats,
        grid_t[j_idx],
        steps,
        inside,
        sd_p,
        sd_v,
    )


# --------------------------------------------------------------------------------------------------------------
# Result
# --------------------------------------------------------------------------------------------------------------


@dataclass
class MotionResult:
    """True motion, IMU truth and OXTS records of one synthetic drive (see the module docstring for conventions).

    Arrays ending in _100hz have one row per 100 Hz record (M); _scan ones one row per scan (N).
    """

    config: MotionConfig
    seed: int
    times_100hz_ns: np.ndarray  # (M,) int64, non-decreasing (equal only at duplicated records)
    scan_times_ns: np.ndarray  # (N,) int64
    T_world_imu_100hz: np.ndarray  # (M, 4, 4) true
    T_world_imu_scan: np.ndarray  # (N, 4, 4) true, at the exact scan times
    T_layout_world: np.ndarray  # (4, 4): p_layout = T_layout_world p_world
    lat0: float  # geodetic of the world origin (deg, deg, m)
    lon0: float
    alt0: float
    oxts_100hz: np.ndarray  # (M,) OXTS_DTYPE records
    oxts_scan: np.ndarray  # (N,) the 100 Hz records nearest each scan
    scan_oxts_index: np.ndarray  # (N,) index into the 100 Hz records
    accel_bias: np.ndarray  # (3,) turn-on accelerometer bias, KITTI body axes (m/s^2)
    gyro_bias: np.ndarray  # (3,) turn-on gyro bias, KITTI body axes (rad/s)
    accel_bias_100hz: np.ndarray  # (M, 3) the bias in each record (constant unless bias_random_walk)
    gyro_bias_100hz: np.ndarray  # (M, 3)
    true_lla_100hz: np.ndarray  # (M, 3) lat (deg), lon (deg), alt (m)
    true_velocity_ned: np.ndarray  # (M, 3)
    true_C_b_n_100hz: np.ndarray  # (M, 3, 3) Groves' C_b^n (FRD -> NED)
    true_euler_100hz: np.ndarray  # (M, 3) KITTI roll, pitch, yaw
    true_imu_100hz: np.ndarray  # (M, 6) noise- and bias-free ax, ay, az, wx, wy, wz (KITTI body axes)
    oxts_pos_error_ned: np.ndarray  # (M, 3) reported - true position (m), local NED
    oxts_vel_error_ned: np.ndarray  # (M, 3)
    oxts_att_error: np.ndarray  # (M, 3) reported - true roll, pitch, yaw (rad)
    jump_times_ns: np.ndarray  # (J,) instants of the OXTS position jumps
    jump_steps_ned: np.ndarray  # (J, 3) their steps (m)
    oxts_outage_100hz: np.ndarray  # (M,) bool: the record lies inside a configured GPS outage
    true_scan_lla: np.ndarray  # (N, 3)
    true_scan_velocity_ned: np.ndarray  # (N, 3)
    trajectory: VehicleTrajectory
    R_world_layout: np.ndarray  # (3, 3)
    p0_layout: np.ndarray  # (3,) the world origin in layout coordinates

    @property
    def n_scans(self) -> int:
        """Number of scans N."""
        return int(self.scan_times_ns.shape[0])

    def poses_at(self, times_ns: np.ndarray) -> np.ndarray:
        """True T_world<-imu (K, 4, 4) at any instants (int64 ns), e.g. per LiDAR firing within a sweep."""
        t = (np.asarray(times_ns, dtype=np.int64) - self.config.start_time_ns) * 1e-9
        ev = self.trajectory.evaluate(np.atleast_1d(t))
        return _world_poses(ev["p"], ev["R"], self.R_world_layout, self.p0_layout)

    @property
    def oxts_scan_times_ns(self) -> np.ndarray:
        """Stamps of the synced records (N,): the 100 Hz stamps nearest the scans (the sync drive's oxts stamps)."""
        return self.times_100hz_ns[self.scan_oxts_index]

    def tau_100hz(self) -> np.ndarray:
        """Step lengths (M,) in s ending at each record; the first is the nominal step (its IMU covers that)."""
        ns = self.times_100hz_ns
        first = NS / self.config.imu_rate_hz
        return np.concatenate([[round(first) * 1e-9], np.diff(ns) * 1e-9])


def _world_poses(
    p_layout: np.ndarray, R_layout_body: np.ndarray, R_world_layout: np.ndarray, p0_layout: np.ndarray
) -> np.ndarray:
    """T_world<-imu from layout-frame positions and attitudes; world = ENU at p0 (rotation R_world_layout)."""
    T = np.zeros((p_layout.shape[0], 4, 4))
    T[:, :3, :3] = R_world_layout @ R_layout_body
    T[:, :3, 3] = (p_layout - p0_layout) @ R_world_layout.T
    T[:, 3, 3] = 1.0
    return T


# --------------------------------------------------------------------------------------------------------------
# The simulation
# --------------------------------------------------------------------------------------------------------------


def _sample_times(
    n_scans: int, cfg: MotionConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unique 100 Hz instants ns, record -> unique index, scan instants ns), all int64 ns since the Unix epoch."""
    tm = cfg.timing
    step = NS / cfg.imu_rate_hz
    scan_step = NS / cfg.scan_rate_hz
    phase = rng.uniform(0.0, 1.0 / cfg.imu_rate_hz) if tm.scan_phase_s is None else tm.scan_phase_s
    lead = round((tm.lead_s + phase) * NS)
    k = np.arange(n_scans)
    scan_jit = np.clip(rng.standard_normal(n_scans) * tm.scan_jitter_s * NS, -0.3 * scan_step, 0.3 * scan_step)
    scan_ns = cfg.start_time_ns + lead + np.round(k * scan_step + scan_jit).astype(np.int64)
    end = int(scan_ns[-1] - cfg.start_time_ns) + round(tm.tail_s * NS)
    m = int(np.ceil(end / step)) + 1
    jit = np.clip(rng.standard_normal(m) * tm.imu_jitter_s * NS, -0.3 * step, 0.3 * step)
    jit[0] = 0.0
    imu_ns = cfg.start_time_ns + np.round(np.arange(m) * step + jit).astype(np.int64)
    keep = np.ones(m, dtype=bool)
    duration = (imu_ns[-1] - imu_ns[0]) * 1e-9
    for _ in range(rng.poisson(tm.hole_rate_hz * duration)):
        start = int(rng.integers(1, m - 1))
        length = int(rng.integers(tm.hole_len_samples[0], tm.hole_len_samples[1] + 1))
        keep[start : min(start + length, m - 1)] = False
    imu_ns = imu_ns[keep]
    record_index = np.arange(imu_ns.shape[0])
    n_rep = rng.poisson(tm.repeat_rate_hz * duration)
    if n_rep:
        dup = rng.integers(1, imu_ns.shape[0] - 1, size=n_rep)
        record_index = np.sort(np.concatenate([record_index, dup]), kind="stable")
    return imu_ns, record_index, scan_ns


def _nearest(sorted_ns: np.ndarray, query_ns: np.ndarray) -> np.ndarray:
    """Index of the nearest element of a sorted int64 array for each query (ties go to the earlier one)."""
    j = np.clip(np.searchsorted(sorted_ns, query_ns), 1, sorted_ns.shape[0] - 1)
    before = query_ns - sorted_ns[j - 1]
    after = sorted_ns[j] - query_ns
    return np.where(before <= after, j - 1, j)


def level_frame(roll: np.ndarray, pitch: np.ndarray, vec_body: np.ndarray) -> np.ndarray:
    """Body (KITTI) vectors rotated into the level heading-aligned frame: Ry(pitch) Rx(roll) v (reference.md §1)."""
    return np.einsum("kij,kj->ki", rot_y(pitch) @ rot_x(roll), vec_body)


def simulate_motion(layout: RoadLayout, n_scans: int, seed: int, config: MotionConfig | None = None) -> MotionResult:
    """Drive along ``layout`` for ``n_scans`` scans: true poses, IMU truth, 100 Hz and synced OXTS records."""
    cfg = config or MotionConfig()
    if n_scans < 1:
        raise MotionError(f"n_scans must be >= 1, got {n_scans}")
    if cfg.imu_grade not in IMU_GRADES:
        raise MotionError(f"unknown IMU grade {cfg.imu_grade!r}; choose one of {sorted(IMU_GRADES)}")
    grade = IMU_GRADES[cfg.imu_grade]
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(7)]
    rng_times, rng_traj, rng_bias, rng_noise, rng_oxts, rng_jump, rng_outage = streams

    imu_ns, rec, scan_ns = _sample_times(n_scans, cfg, rng_times)
    t0 = cfg.start_time_ns
    step_ns = round(NS / cfg.imu_rate_hz)
    # unique epochs plus one virtual epoch a nominal step before the first (the first record's interval)
    ep_ns = np.concatenate([[imu_ns[0] - step_ns], imu_ns])
    t_ep = (ep_ns - t0) * 1e-9
    t_scan = (scan_ns - t0) * 1e-9
    traj = make_trajectory(layout, cfg, float(t_ep[-1]) + 1.0, rng_traj)
    lc = layout.config
    truth = geodetic_truth(traj, np.concatenate([t_ep, t_scan]), lc.lat0, lc.lon0, lc.alt0)
    ne = t_ep.shape[0]

    # IMU truth per unique epoch (FRD), then KITTI axes
    tau = np.diff(ep_ns) * 1e-9
    f_b, w_b = imu_from_trajectory(
        tau, np.radians(truth.lat_deg[:ne]), truth.alt[:ne], truth.v_ned[:ne], truth.C_b_n[:ne]
    )
    f_k, w_k = f_b * np.array([1.0, -1.0, -1.0]), w_b * np.array([1.0, -1.0, -1.0])
    nu = ne - 1

    ba0, bg0, ba, bg, acc_meas, gyr_meas = imu_measurements(
        grade, f_k, w_k, tau, cfg.bias_random_walk, rng_bias, rng_noise
    )
    err = ins_errors(cfg.oxts, t_ep[1:], cfg.imu_rate_hz, rng_oxts, rng_jump, rng_outage)
    pos_e, vel_e, att_e, q_u = err.pos_ned, err.vel_ned, err.att, err.quality
    ox = cfg.oxts

    # reported INS solution
    sl = slice(1, ne)
    lat_r, lon_r = np.radians(truth.lat_deg[sl]), np.radians(truth.lon_deg[sl])
    C0 = C_ecef_enu(np.radians(lc.lat0), np.radians(lc.lon0))
    C_layout_enu = np.swapaxes(C0, -1, -2) @ C_ecef_enu(lat_r, lon_r)  # local ENU -> layout
    err_enu = np.stack([pos_e[:, 1], pos_e[:, 0], -pos_e[:, 2]], -1)
    p_rep = truth.p_layout[sl] + np.einsum("kij,kj->ki", C_layout_enu, err_enu)
    lat_m, lon_m, alt_m = pymap3d.enu2geodetic(p_rep[:, 0], p_rep[:, 1], p_rep[:, 2], lc.lat0, lc.lon0, lc.alt0)
    v_rep = truth.v_ned[sl] + vel_e
    eul = truth.euler[sl] + att_e
    eul[:, 2] = np.angle(np.exp(1j * eul[:, 2]))  # yaw in (-pi, pi]
    roll_m, pitch_m, yaw_m = eul[:, 0], eul[:, 1], eul[:, 2]
    vn, ve, vu = v_rep[:, 0], v_rep[:, 1], -v_rep[:, 2]

    recs = np.zeros(nu, dtype=OXTS_DTYPE)
    recs["lat"], recs["lon"], recs["alt"] = lat_m, lon_m, alt_m
    recs["roll"], recs["pitch"], recs["yaw"] = roll_m, pitch_m, yaw_m
    recs["vn"], recs["ve"], recs["vu"] = vn, ve, vu
    recs["vf"] = ve * np.cos(yaw_m) + vn * np.sin(yaw_m)
    recs["vl"] = ve * np.sin(yaw_m) - vn * np.cos(yaw_m)  # sign as on the real records (module docstring)
    for names, vec in ((("ax", "ay", "az"), acc_meas), (("wx", "wy", "wz"), gyr_meas)):
        for name, col in zip(names, vec.T, strict=True):
            recs[name] = col
    for names, vec in ((("af", "al", "au"), acc_meas), (("wf", "wl", "wu"), gyr_meas)):
        lev = level_frame(roll_m, pitch_m, vec)
        for name, col in zip(names, lev.T, strict=True):
            recs[name] = col
    # accuracies: RMS of the 2-D (north, east) error implied by the model at this instant (the nominal value,
    # never 0, when the errors are switched off, so that a filter's R stays positive)
    sd_p = np.hypot(ox.pos_sigma_h * q_u[:, None], err.pos_acc_extra[:, :2])
    sd_v = np.hypot(ox.vel_sigma * q_u[:, None], err.vel_acc_extra[:, :2])
    recs["pos_accuracy"] = np.hypot(sd_p[:, 0], sd_p[:, 1])
    recs["vel_accuracy"] = np.hypot(sd_v[:, 0], sd_v[:, 1])
    recs["navstat"] = np.where(err.outage, ox.outage_navstat, cfg.navstat)
    recs["numsats"] = err.numsats
    recs["posmode"] = recs["velmode"] = np.where(err.outage, ox.outage_gps_mode, cfg.gps_mode)
    recs["orimode"] = cfg.gps_mode

    # records (duplicates repeat a unique epoch), scan sync, world poses
    times_ns = imu_ns[rec]
    scan_idx_u = _nearest(imu_ns, scan_ns)
    first_rec = np.searchsorted(rec, np.arange(nu))  # first record of each unique epoch
    scan_idx = first_rec[scan_idx_u]
    p_scan = truth.p_layout[ne:]
    R_scan = truth.R_layout_body[ne:]
    lat_w, lon_w, alt_w = truth.lat_deg[ne], truth.lon_deg[ne], truth.alt[ne]
    C_w = C_ecef_enu(np.radians(lat_w), np.radians(lon_w))
    R_world_layout = C_w.T @ C0
    p0 = p_scan[0].copy()
    T_scan = _world_poses(p_scan, R_scan, R_world_layout, p0)
    T_u = _world_poses(truth.p_layout[sl], truth.R_layout_body[sl], R_world_layout, p0)
    T_layout_world = np.eye(4)
    T_layout_world[:3, :3] = R_world_layout.T
    T_layout_world[:3, 3] = p0
    oxts_100 = recs[rec]
    lla = np.stack([truth.lat_deg, truth.lon_deg, truth.alt], -1)
    return MotionResult(
        config=cfg,
        seed=seed,
        times_100hz_ns=times_ns,
        scan_times_ns=scan_ns,
        T_world_imu_100hz=T_u[rec],
        T_world_imu_scan=T_scan,
        T_layout_world=T_layout_world,
        lat0=float(lat_w),
        lon0=float(lon_w),
        alt0=float(alt_w),
        oxts_100hz=oxts_100,
        oxts_scan=oxts_100[scan_idx].copy(),
        scan_oxts_index=scan_idx,
        accel_bias=ba0,
        gyro_bias=bg0,
        accel_bias_100hz=ba[rec],
        gyro_bias_100hz=bg[rec],
        true_lla_100hz=lla[sl][rec],
        true_velocity_ned=truth.v_ned[sl][rec],
        true_C_b_n_100hz=truth.C_b_n[sl][rec],
        true_euler_100hz=truth.euler[sl][rec],
        true_imu_100hz=np.concatenate([f_k, w_k], -1)[rec],
        oxts_pos_error_ned=pos_e[rec],
        oxts_vel_error_ned=vel_e[rec],
        oxts_att_error=att_e[rec],
        jump_times_ns=np.round(t0 + err.jump_times_s * NS).astype(np.int64),
        jump_steps_ned=err.jump_steps_ned,
        oxts_outage_100hz=err.outage[rec],
        true_scan_lla=lla[ne:],
        true_scan_velocity_ned=truth.v_ned[ne:],
        trajectory=traj,
        R_world_layout=R_world_layout,
        p0_layout=p0,
    )
