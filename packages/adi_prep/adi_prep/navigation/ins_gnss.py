"""The loosely-coupled INS/GNSS filter run over an OXTS record series, and its RTS-smoothed solution.

Inputs are OXTS records (structured array with the 30 KITTI OXTS fields) and their timestamps. The IMU input is
the body-frame ax..az, wx..wz (converted to forward-right-down, reference.md §1); the aiding measurements are the
OXTS position (lever arm zero: the OXTS reports its IMU's own position), its attitude at 10 Hz, optionally its
velocity. The grid and IMU averaging follow navigation.epochs.

States (NavConfig.filter_states; filter.StateLayout):
- 'auto' (default): 18 states on ~100 Hz input (15 navigation + 3 Gauss-Markov states of the OXTS position error),
  21 on 10 Hz input with attitude aiding (+ 3 of the OXTS attitude error). The OXTS solution is itself an INS/GNSS
  output whose errors are correlated over tens of seconds: z = p_oxts - p_ins = e_p - dp + white, and the INS
  starts at the first OXTS position and attitude, so P0 correlates dp with e_p (and dpsi with e_a).
- '15': the 3MT paper's plain filter: 15 navigation states, the OXTS errors white noise in R.

Noise (navigation.noise): the point-sampled 10 Hz IMU gets the sampling-error variances fitted to real KITTI
drives, per step and body axis, rotated into NED; ~100 Hz interval means get the sensor PSDs only (plus the
sampling model on steps interpolated across a timestamp hole). Velocity aiding keeps white measurements whose
R is inflated by (1 + rho)/(1 - rho), rho = exp(-dt/T_c) (AR(1) variance of the mean).

Each measurement group (position, attitude, velocity) is gated on its own (chi-square, ``gate_probability``).
A group that fails the gate is one of three things, decided by the OXTS record's own self-consistency
(navigation.oxts_checks) since that group's last accepted update:
- position, and the OXTS position moved unlike its own velocity integral since the last accepted update: the
  measurement is rejected as an outlier; if the rejections persist ``step_confirm_s`` seconds the OXTS error
  has stepped, the step is taken into its error states (covariance widened by the squared innovation) and
  reported;
- position with a self-consistent OXTS, or attitude (the OXTS attitude is its own 100 Hz solution, far better
  than an integration of 10 Hz samples: it never steps): the filter drifted, not OXTS. Its navigation
  covariance is inflated until the innovation passes (the filter re-converges to OXTS), and the
  re-convergence is reported;
- velocity group: rejected (no step logic).
NIS statistics use the innovation before any inflation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from adi_prep.navigation.earth import ECC2, R0, skew
from adi_prep.navigation.epochs import (
    Epochs,
    NavigationError,
    clean_epochs,
    imu_from_records,
    interval_means,
    resolve_averaging,
    spline_interval_means,
)
from adi_prep.navigation.filter import (
    ATT,
    BA,
    BG,
    DIM_NAV,
    POS,
    VEL,
    StateLayout,
    discretize,
    error_state_F_segment,
    kf_update,
    make_kalman_filter,
    position_scale,
    rts_smooth,
)
from adi_prep.navigation.filter_records import (
    FilterRun,
    Innovation,
    Measurements,
    NavConfig,
    NavSolution,
    OxtsStep,
    Reconvergence,
    measurements_from_records,
)
from adi_prep.navigation.frames import C_b_n_from_kitti_euler
from adi_prep.navigation.ins import NavState, mechanize
from adi_prep.navigation.noise import rotate_body_variances, sampling_variances

__all__ = ["Epochs", "FilterRun", "Innovation", "NavConfig", "NavSolution", "NavigationError", "OxtsStep",
           "Reconvergence", "clean_epochs", "filter_solution", "run_filter", "smoother_solution",
           "spline_interval_means"]

#: attitude, velocity, position: the states inflated when the filter re-converges to a self-consistent OXTS
NAV_INFLATE = slice(0, 9)
#: target NIS per dimension after an inflation (the chi-square median is about 0.8 per dimension for 3)
_RECONVERGE_TARGET = 1.0


def _inflation(dt: float, corr_time: float) -> float:
    """Variance inflation (1 + rho)/(1 - rho), rho = exp(-dt/T_c), for time-correlated measurement errors."""
    if corr_time <= 0:
        return 1.0
    rho = math.exp(-dt / corr_time)
    return (1.0 + rho) / (1.0 - rho)


def _scale(L: float, h: float) -> np.ndarray:
    """position_scale for one epoch with scalar floats (R_N + h, (R_E + h) cos L, 1)."""
    sL = math.sin(L)
    e2s = 1.0 - ECC2 * sL * sL
    return np.array([R0 * (1.0 - ECC2) / (e2s * math.sqrt(e2s)) + h, (R0 / math.sqrt(e2s) + h) * math.cos(L), 1.0])


def _apply_correction(pos: np.ndarray, vel: np.ndarray, C: np.ndarray, dx: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Correct a nominal solution with an error estimate: p -= dp, v -= dv, C = (I - [dpsi x]) C (reference §3)."""
    p = pos - dx[POS] / _scale(float(pos[0]), float(pos[2]))
    v = vel - dx[VEL]
    a0, a1, a2 = (float(x) for x in dx[ATT])
    ang = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    # exact rotation by -dpsi (equals I - [dpsi x] to first order)
    if ang > 1e-12:
        s1, c1 = math.sin(ang) / ang, (1.0 - math.cos(ang)) / (ang * ang)
    else:
        s1, c1 = 1.0, 0.5
    K = np.array([[0.0, a2, -a1], [-a2, 0.0, a0], [a1, -a0, 0.0]])  # [-dpsi x]
    Rm = np.eye(3) + s1 * K + c1 * (K @ K)
    return p, v, Rm @ C




@dataclass
class FilterInputs:
    """What the forward pass needs, prepared once: grid, IMU step means, measurements, layout."""

    epochs: Epochs
    f_avg: np.ndarray  # (M-1, 3) FRD
    w_avg: np.ndarray  # (M-1, 3)
    point_samples: bool
    meas: Measurements
    is_meas: np.ndarray  # (M,) bool: a measurement epoch
    layout: StateLayout
    use_att: bool
    dw: np.ndarray  # (M-1, 3) change of the sampled angular rate across each step
    df: np.ndarray  # (M-1, 3) change of the sampled specific force
    interp_step: np.ndarray  # (M-1,) bool: the step uses IMU values interpolated across a hole
    config: NavConfig  # the configuration in force for this input rate (NavConfig.for_input)
    scale_pos: np.ndarray  # (N, 3) per record: factor on the OXTS position error model (adaptive passes)
    scale_att: np.ndarray  # (N, 3) per record: factor on the white OXTS attitude noise
    problems: list[str] = field(default_factory=list)


def prepare_inputs(t: np.ndarray, rec: np.ndarray, cfg: NavConfig, source: str,
                   scales: tuple[np.ndarray, np.ndarray] | None = None) -> FilterInputs:
    """Epoch cleaning, IMU averaging, measurements and the measurement epochs (at least aid_interval apart)."""
    f_all, w_all, problems = imu_from_records(rec, source)
    ep = clean_epochs(t, f_all, w_all, cfg.hole_factor, source)
    problems += ep.problems
    meas = measurements_from_records(np.asarray(t, dtype=float), rec, w_all, cfg)
    n_bad = int((~meas.usable).sum())
    if n_bad:
        problems.append(f"{source}: {n_bad} records with bad navstat/accuracy: not used as measurements (coasting)")
    tau = np.diff(ep.t)
    mode = resolve_averaging(cfg.imu_average, tau)
    f_avg, w_avg = interval_means(ep, mode)
    point_samples = mode in ("trapezoid", "spline")
    cfg = cfg.for_input(point_samples)
    use_att = cfg.attitude_aiding == "on" or (cfg.attitude_aiding == "auto" and point_samples)
    augmented = cfg.filter_states == "auto"
    layout = StateLayout(pos_error=augmented and cfg.pos_corr_time_s > 0,
                         att_error=augmented and use_att and cfg.att_corr_time_s > 0)
    med = float(np.median(tau))
    is_meas = np.zeros(len(ep.t), dtype=bool)
    last_t = -np.inf
    for k, r in enumerate(ep.record):
        if r >= 0 and meas.usable[r] and ep.t[k] - last_t >= cfg.aid_interval_s - 0.5 * med:
            is_meas[k] = True
            last_t = ep.t[k]
    interp_step = (ep.record[1:] < 0) | (ep.record[:-1] < 0)
    return FilterInputs(ep, f_avg, w_avg, point_samples, meas, is_meas, layout, use_att,
                        np.diff(ep.w_b, axis=0), np.diff(ep.f_b, axis=0), interp_step, cfg,
                        *(scales if scales is not None else (np.ones((len(rec), 3)), np.ones((len(rec), 3)))),
                        problems)


def initial_covariance(inp: FilterInputs, cfg: NavConfig, r0: int) -> np.ndarray:
    """P0: the INS starts at the first OXTS position and attitude, so its errors equal the OXTS errors there."""
    lay = inp.layout
    sp = float(inp.meas.pos_sigma[r0])
    gm_var = cfg.pos_error_sigma(sp) ** 2
    white_pos = cfg.pos_white_sigma**2
    att_var = np.asarray(cfg.att_sigma_rad, dtype=float) ** 2
    att_white = np.asarray(cfg.att_white_sigma_rad, dtype=float) ** 2
    P0 = np.zeros((lay.n, lay.n))
    P0[ATT, ATT] = np.diag(np.asarray(cfg.init_att_sigma_rad) ** 2)
    P0[VEL, VEL] = np.eye(3) * cfg.init_vel_sigma**2
    P0[POS, POS] = np.diag(gm_var + white_pos)
    P0[BA, BA] = np.eye(3) * cfg.init_accel_bias_sigma**2
    P0[BG, BG] = np.eye(3) * cfg.init_gyro_bias_sigma**2
    if lay.gm is not None:  # dp0 = e_p0 + white
        P0[lay.gm, lay.gm] = P0[POS, lay.gm] = P0[lay.gm, POS] = np.diag(gm_var)
    if inp.use_att:  # dpsi0 = e_a0 + white
        P0[ATT, ATT] = np.diag(att_var + att_white)
        if lay.ga is not None:
            P0[lay.ga, lay.ga] = P0[ATT, lay.ga] = P0[lay.ga, ATT] = np.diag(att_var)
    return P0


def segment_noise(inp: FilterInputs, cfg: NavConfig, a: int, b: int, sig_now: float, v_seg: np.ndarray,
                  c_seg: np.ndarray, scale_pos: np.ndarray, scale_att: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    """Diagonal PSDs (nx,) and optional full per-step covariances (b-a, nx, nx) of the IMU sampling error."""
    lay = inp.layout
    psd = [cfg.sensor_psd()]
    if lay.gm is not None:
        psd.append(cfg.pos_error_psd(sig_now) * scale_pos)
    if lay.ga is not None:
        psd.append(2.0 * np.asarray(cfg.att_sigma_rad, dtype=float) ** 2 / cfg.att_corr_time_s)
    q_psd = np.concatenate(psd)
    sampled = np.ones(b - a, dtype=bool) if inp.point_samples else inp.interp_step[a:b]
    if not sampled.any():
        return q_psd, None
    tau = np.diff(inp.epochs.t[a:b + 1])
    speed = np.hypot(v_seg[:-1, 0], v_seg[:-1, 1])
    q_g, q_a = sampling_variances(cfg.sampling, tau, inp.dw[a:b], inp.df[a:b], speed)
    q_g[~sampled] = 0.0
    q_a[~sampled] = 0.0
    extra = np.zeros((b - a, lay.n, lay.n))
    extra[:, ATT, ATT] = rotate_body_variances(c_seg[:-1], q_g)
    extra[:, VEL, VEL] = rotate_body_variances(c_seg[:-1], q_a)
    return q_psd, extra


@dataclass
class _Pass:
    """Mutable state of the forward pass between epochs."""

    x: np.ndarray
    P: np.ndarray
    b_hat: np.ndarray  # (6,) accel, gyro bias removed from the IMU by the nominal solution
    sig_now: float
    scale_pos: np.ndarray  # (3,) factor on the OXTS position error model over the current segment
    scale_att: np.ndarray  # (3,) factor on the attitude budget (white R, gyro sampling Q) over the segment
    last_ok: dict[str, int]  # kind -> record index (position in time order) of the last accepted update
    first_reject_t: dict[str, float | None]


@dataclass
class _Group:
    """One measurement group at one epoch: z = H x + white (R_diag)."""

    kind: str
    z: np.ndarray
    H: np.ndarray
    R_diag: np.ndarray


def measurement_groups(inp: FilterInputs, cfg: NavConfig, r: int, pos: np.ndarray, vel: np.ndarray,
                       att: np.ndarray, dt_aid: float) -> list[_Group]:
    """Position (+ attitude with aiding, + velocity if asked) measurement groups of record r at the nominal."""
    lay, meas = inp.layout, inp.meas
    H_pos = np.zeros((3, lay.n))
    H_pos[:, POS] = -np.eye(3)
    sig = cfg.pos_error_sigma(float(meas.pos_sigma[r]))
    if lay.gm is not None:
        H_pos[:, lay.gm] = np.eye(3)
        R_pos = np.full(3, cfg.pos_white_sigma**2) * inp.scale_pos[r]
    else:  # the whole OXTS position error is white
        R_pos = (sig**2 + cfg.pos_white_sigma**2) * inp.scale_pos[r]
    z_pos = (meas.pos[r] - pos) * _scale(float(pos[0]), float(pos[2]))
    groups = [_Group("position", z_pos, H_pos, R_pos)]
    if inp.use_att and np.all(np.isfinite(meas.C_b_n[r])):
        D = att @ meas.C_b_n[r].T  # = I + [(dpsi_ins - dpsi_oxts) x]
        H_att = np.zeros((3, lay.n))
        H_att[:, ATT] = np.eye(3)
        R_att = np.asarray(cfg.att_white_sigma_rad, dtype=float) ** 2
        if lay.ga is not None:
            H_att[:, lay.ga] = -np.eye(3)  # z = dpsi_ins - e_a + white
        else:
            R_att = R_att + np.asarray(cfg.att_sigma_rad, dtype=float) ** 2
        R_att = R_att * inp.scale_att[r]
        z_att = 0.5 * np.array([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
        groups.append(_Group("attitude", z_att, H_att, R_att))
    if cfg.use_velocity and np.all(np.isfinite(meas.vel[r])):
        H_vel = np.zeros((3, lay.n))
        H_vel[:, VEL] = -np.eye(3)
        infl = _inflation(dt_aid, cfg.vel_corr_time_s)
        groups.append(_Group("velocity", meas.vel[r] - vel, H_vel, np.full(3, meas.vel_sigma[r] ** 2 * infl)))
    return groups


def _nis(g: _Group, x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Innovation y, its covariance S and d2 = y^T S^-1 y of one group against the prior (x, P)."""
    y = g.z - g.H @ x
    S = g.H @ P @ g.H.T + np.diag(g.R_diag)
    return y, S, float(y @ np.linalg.solve(S, y))


def _inflate_nav(P: np.ndarray, s: float) -> np.ndarray:
    """D P D with D = sqrt(s) on attitude, velocity and position (keeps P positive definite and its correlations)."""
    d = np.ones(P.shape[0])
    d[NAV_INFLATE] = math.sqrt(s)
    return P * d[:, None] * d[None, :]


def _oxts_jumped(cfg: NavConfig, st: _Pass, rank: int, jumps: dict[str, np.ndarray]) -> bool:
    """The OXTS position moved unlike its own velocity integral since the last accepted position update."""
    cs, ts = jumps["position"], jumps["t"]
    last = st.last_ok.get("position", 0)
    moved = float(np.linalg.norm(cs[rank] - cs[last]))
    return moved > cfg.oxts_jump_m + cfg.oxts_jump_m_per_s * float(ts[rank] - ts[last])


def _reconverge(st: _Pass, g: _Group, y: np.ndarray) -> float:
    """Inflate the navigation covariance until the group's NIS per dimension is _RECONVERGE_TARGET; the factor."""
    s_tot = 1.0
    for _ in range(40):
        _, _, d2_now = _nis(g, st.x, st.P)
        if d2_now <= _RECONVERGE_TARGET * len(y):
            break
        s = max(2.0, d2_now / (_RECONVERGE_TARGET * len(y)))
        st.P = _inflate_nav(st.P, s)
        s_tot *= s
    return s_tot


def _take_step(inp: FilterInputs, st: _Pass, g: _Group, y: np.ndarray) -> None:
    """Widen the OXTS position error states by the step (15 states: re-converge the navigation states to it)."""
    err = inp.layout.gm
    if err is not None:
        st.P = st.P.copy()
        st.P[err, err] += np.diag(y**2)
    else:  # the OXTS error is white in R
        _, _, d2_now = _nis(g, st.x, st.P)
        st.P = _inflate_nav(st.P, max(1.0, d2_now / len(y)))


def gate_groups(inp: FilterInputs, cfg: NavConfig, st: _Pass, groups: list[_Group], t_k: float, r: int,
                rank: int, jumps: dict[str, np.ndarray], gates: dict[int, float],
                out_steps: list[OxtsStep], out_reconv: list[Reconvergence]) -> list[Innovation]:
    """Decide each group (update / rejected / step / reconverged, module docstring); may widen or inflate st.P.

    Position, with the OXTS having jumped relative to its velocity since the last accepted update: rejected; a
    step once rejected for step_confirm_s, or as soon as it passes the gate again after rejections (the INS
    uncertainty grew while it coasted: the offset is still the OXTS's, not motion). Position or attitude failing
    the gate without such a jump (the OXTS attitude never jumps: it is its own 100 Hz INS, far better than an
    integration of 10 Hz samples): the filter drifted and re-converges. Velocity failing the gate: rejected.
    """
    infos: list[Innovation] = []
    for g in groups:
        y, S, d2 = _nis(g, st.x, st.P)
        passes = d2 <= gates[len(y)]
        first = st.first_reject_t.get(g.kind)
        jumped = g.kind == "position" and _oxts_jumped(cfg, st, rank, jumps)
        if jumped and (not passes or first is not None):
            if first is not None and (passes or t_k - first >= cfg.step_confirm_s):
                _take_step(inp, st, g, y)
                action = "step"
                out_steps.append(OxtsStep(t_k, r, g.kind, y.copy(), float(t_k - first)))
            else:
                action = "rejected"
                if first is None:
                    st.first_reject_t[g.kind] = t_k
        elif not passes and g.kind in ("position", "attitude"):
            out_reconv.append(Reconvergence(t_k, r, g.kind, float(np.linalg.norm(y)), _reconverge(st, g, y)))
            action = "reconverged"
        else:
            action = "update" if passes else "rejected"
        if action != "rejected":
            st.first_reject_t[g.kind] = None
            st.last_ok[g.kind] = rank
        infos.append(Innovation(t_k, r, g.kind, y.copy(), np.diag(S).copy(), d2, action != "rejected", action,
                                g.R_diag.copy()))
    return infos


def _propagate(inp: FilterInputs, cfg: NavConfig, st: _Pass, a: int, b: int, out: dict) -> None:
    """Mechanize epochs a..b, build Phi and Q, propagate P (and x where it is not zero); fills the arrays in out."""
    ep, lay = inp.epochs, inp.layout
    tau = np.diff(ep.t[a:b + 1])
    pos, vel, att = out["pos"], out["vel"], out["att"]
    nav = NavState(pos[a, 0], pos[a, 1], pos[a, 2], vel[a], att[a])
    fa = inp.f_avg[a:b] - st.b_hat[:3]
    wa = inp.w_avg[a:b] - st.b_hat[3:]
    p_seg, v_seg, c_seg = mechanize(nav, tau, fa, wa)
    pos[a + 1:b + 1], vel[a + 1:b + 1], att[a + 1:b + 1] = p_seg[1:], v_seg[1:], c_seg[1:]
    out["bias"][a + 1:b + 1] = st.b_hat
    F = error_state_F_segment(p_seg[0, 0], p_seg[0, 2], v_seg[:-1], c_seg[:-1], fa,
                              tau_meas=cfg.pos_error_corr_time(st.sig_now) if lay.pos_error else None,
                              tau_att_meas=cfg.att_corr_time_s if lay.att_error else None)
    if lay.n != F.shape[-1]:  # a layout without e_p (or e_a) selects its blocks from the full F
        F = F[:, lay.index][:, :, lay.index] if F.shape[-1] == 21 else F[:, :lay.n, :lay.n]
    q_psd, q_extra = segment_noise(inp, cfg, a, b, st.sig_now, v_seg, c_seg, st.scale_pos, st.scale_att)
    Phi, Q = discretize(F, tau, q_psd, q_extra)
    out["Phi"][a:b] = Phi
    out["Q"][a:b] = Q
    # closed loop: the navigation part of x is zero between updates and F has no OXTS-error -> navigation
    # coupling, so only the (diagonal) OXTS-error block propagates: batched
    nav_zero = not st.x[:DIM_NAV].any()
    P = st.P
    for j in range(b - a):
        k = a + j + 1
        Pk = out["P_post"][k]
        np.matmul(Phi[j] @ P, Phi[j].T, out=Pk)
        Pk += Q[j]
        P = Pk
        if not nav_zero:
            st.x = Phi[j] @ st.x
            out["x_prior"][k] = st.x
            out["x_post"][k] = st.x
    if nav_zero and st.x.any():
        ext = slice(DIM_NAV, lay.n)  # the measurement-error states: diagonal Gauss-Markov blocks
        gm = st.x[ext] * np.cumprod(Phi[:, ext, ext].diagonal(axis1=1, axis2=2), axis=0)
        out["x_prior"][a + 1:b + 1, ext] = gm
        out["x_post"][a + 1:b + 1, ext] = gm
        st.x = out["x_post"][b].copy()
    st.P = P.copy()


def _update_and_feedback(inp: FilterInputs, cfg: NavConfig, st: _Pass, groups: list[_Group],
                         infos: list[Innovation], k: int, kf, out: dict) -> None:
    """One joint Kalman update with the accepted groups, then the closed-loop feedback of the navigation states."""
    used = [g for g, i in zip(groups, infos, strict=True) if i.accepted]
    if not used:
        return
    nx = inp.layout.n
    out["upd_idx"].append(k)
    out["upd_P"].append(st.P.copy())
    z = np.concatenate([g.z for g in used])
    H = np.concatenate([g.H for g in used])
    R = np.diag(np.concatenate([g.R_diag for g in used]))
    kf.x = st.x.reshape(nx, 1).copy()
    kf.P = st.P.copy()
    kf_update(kf, z.reshape(-1, 1), R, H)
    st.x = kf.x[:, 0].copy()
    st.P = 0.5 * (kf.P + kf.P.T)
    if cfg.loop == "closed":  # feed back the navigation states only; the OXTS-error states carry on
        pos, vel, att = out["pos"], out["vel"], out["att"]
        pos[k], vel[k], att[k] = _apply_correction(pos[k], vel[k], att[k], st.x)
        st.b_hat = st.b_hat + np.concatenate([st.x[BA], st.x[BG]])
        out["bias"][k] = st.b_hat
        out["corrections"][k, :DIM_NAV] = st.x[:DIM_NAV]
        st.x = st.x.copy()
        st.x[:DIM_NAV] = 0.0
    out["x_post"][k] = st.x
    out["P_post"][k] = st.P


def _summarise(run_problems: list[str], infos: list[Innovation], steps: list[OxtsStep],
               reconv: list[Reconvergence], cfg: NavConfig, source: str) -> None:
    """Append the run's rejections, steps and re-convergences to its problems."""
    rej = [i for i in infos if not i.accepted]
    if rej:
        kinds = ", ".join(f"{sum(i.kind == k for i in rej)} {k}" for k in ("position", "attitude", "velocity")
                          if any(i.kind == k for i in rej))
        run_problems.append(f"{source}: {len(rej)} measurements rejected by the chi-square gate "
                            f"(p={cfg.gate_probability}; {kinds}); first at t={rej[0].t:.2f} s")
    for s in steps:
        unit = "m" if s.kind == "position" else "rad"
        run_problems.append(f"{source}: OXTS {s.kind} stepped by {np.linalg.norm(s.step):.3f} {unit} at "
                            f"t={s.t:.2f} s (it jumped relative to its own velocity/gyro and stayed; rejected for "
                            f"{s.rejected_s:.1f} s): taken as a step of its error")
    if reconv:
        worst = max(reconv, key=lambda c: c.departure if c.kind == "position" else 0.0)
        run_problems.append(f"{source}: the filter departed from a self-consistent OXTS {len(reconv)} times "
                            f"(first at t={reconv[0].t:.2f} s, largest position departure {worst.departure:.3f} "
                            "m): re-converged by inflating its covariance (not an OXTS step)")


def measurement_noise_scales(run: FilterRun, t_rec: np.ndarray, scales: tuple[np.ndarray, np.ndarray],
                             window_s: float, floor: float = 0.01, cap: float = 10.0
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Windowed covariance matching (Mehra 1970) of the OXTS error model to a drive's accepted innovations.

    For each record, over the accepted innovations within +-window_s/2 (the whole drive when fewer than 20):
    attitude, the factor on the white R with R_hat = mean(y^2) - mean(H P H^T) (the OXTS attitude jitter, which
    the records do not report); position, one factor on the whole OXTS position error (white R and wander PSD),
    lambda = mean(y^2) / mean(S), applied to the current one. (Scaling the gyro sampling Q with the attitude R
    instead was tried: 97 % of the real drives consistent instead of 99 %, and on the synthetic 10 Hz drive the
    smoother's relative rotation 1.4 x the OXTS's instead of 1.02 x.)
    t_rec (N,) record times; scales: the current (N, 3) factors (position, attitude). Clipped to [floor, cap].
    """
    out = []
    for kind, current in (("position", scales[0]), ("attitude", scales[1])):
        inn = [i for i in run.innovations if i.kind == kind and i.action == "update"]
        if len(inn) < 20:
            out.append(current)
            continue
        ti = np.array([i.t for i in inn])
        cum = {k: np.vstack([np.zeros((1, 3)), np.cumsum(v, axis=0)]) for k, v in (
            ("y2", np.array([i.y**2 for i in inn])), ("S", np.array([i.S_diag for i in inn])),
            ("R", np.array([i.R_diag for i in inn])))}
        lo = np.searchsorted(ti, t_rec - 0.5 * window_s, side="left")
        hi = np.searchsorted(ti, t_rec + 0.5 * window_s, side="right")
        few = hi - lo < 20
        lo[few], hi[few] = 0, len(ti)
        n = (hi - lo)[:, None]
        m = {k: (c[hi] - c[lo]) / n for k, c in cum.items()}
        if kind == "position":
            ratio = m["y2"] / m["S"]
        else:
            ratio = np.maximum(m["y2"] - (m["S"] - m["R"]), floor * m["R"]) / m["R"]
        out.append(np.clip(current * ratio, floor, cap))
    return out[0], out[1]


def run_filter(t: np.ndarray, rec: np.ndarray, cfg: NavConfig | None = None, source: str = "OXTS") -> FilterRun:
    """Forward error-state filter over OXTS records rec (N,) at times t (N,) seconds; see module docstring.

    15, 18 or 21 states (module docstring, ``FilterRun.layout``). With ``adaptive_noise`` (10 Hz input) the OXTS
    error model (position: white and wander; attitude: white) is matched to the drive's own innovations over a
    sliding window (measurement_noise_scales) in ``adaptive_passes`` extra passes: the OXTS jitter varies
    500-fold between real drives (heading at standstill: 4e-9 to 2e-6 rad^2 per record) and within long ones,
    and the records carry no attitude accuracy. The factors are in ``FilterRun.noise_scale``.
    """
    cfg = cfg or NavConfig()
    run = _forward_pass(t, rec, cfg, source)
    if not (cfg.adaptive_noise and run.epochs.t.size > 1 and np.median(np.diff(run.epochs.t)) > 0.02):
        return run
    t_rec = np.asarray(t, dtype=float)
    scales = (np.ones((len(rec), 3)), np.ones((len(rec), 3)))
    for _ in range(cfg.adaptive_passes):
        scales = measurement_noise_scales(run, t_rec, scales, cfg.adaptive_window_s, cap=cfg.adaptive_max_scale)
        run = _forward_pass(t, rec, cfg, source, scales)
    return run


def _forward_pass(t: np.ndarray, rec: np.ndarray, cfg: NavConfig, source: str,
                  scales: tuple[np.ndarray, np.ndarray] | None = None) -> FilterRun:
    """One forward pass of the filter with a fixed configuration and per-record noise factors."""
    inp = prepare_inputs(t, rec, cfg, source, scales)
    cfg = inp.config
    ep, lay, meas = inp.epochs, inp.layout, inp.meas
    M, nx = len(ep.t), lay.n
    r0 = int(ep.record[0])
    first = rec[r0]
    init = [first[k] for k in ("lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vu")]
    if not np.all(np.isfinite(np.asarray(init, dtype=float))):
        raise NavigationError(f"{source}: record {r0} (the first) has a non-finite position, attitude or velocity: "
                              "cannot initialise the INS")
    out = {"pos": np.empty((M, 3)), "vel": np.empty((M, 3)), "att": np.empty((M, 3, 3)), "bias": np.zeros((M, 6)),
           "x_post": np.zeros((M, nx)), "x_prior": np.zeros((M, nx)), "P_post": np.empty((M, nx, nx)),
           "corrections": np.zeros((M, nx)), "Phi": np.empty((M - 1, nx, nx)), "Q": np.empty((M - 1, nx, nx)),
           "upd_idx": [], "upd_P": []}
    out["pos"][0] = meas.pos[r0]
    out["vel"][0] = meas.vel[r0]
    out["att"][0] = C_b_n_from_kitti_euler(float(first["roll"]), float(first["pitch"]), float(first["yaw"]))
    P0 = initial_covariance(inp, cfg, r0)
    out["P_post"][0] = P0
    st = _Pass(np.zeros(nx), P0.copy(), np.zeros(6), float(meas.pos_sigma[r0]), inp.scale_pos[r0].copy(),
               inp.scale_att[r0].copy(), {}, {})
    # jump flags in record time order: rank of each kept record, cumulative jump counts per kind
    kept = ep.record[ep.record >= 0]
    rank_of = np.full(len(rec), -1)
    rank_of[kept] = np.arange(len(kept))
    jumps = {"position": np.cumsum(meas.pos_residual[kept], axis=0),
             "attitude": np.cumsum(meas.att_residual[kept], axis=0), "t": np.asarray(t, dtype=float)[kept]}
    st.last_ok = {"position": 0, "attitude": 0}
    gates = {d: float(chi2.ppf(cfg.gate_probability, d)) for d in (3, 6, 9)}
    dt_aid = max(cfg.aid_interval_s, float(np.median(np.diff(ep.t))))
    kf = make_kalman_filter(dim_x=nx)
    infos: list[Innovation] = []
    steps: list[OxtsStep] = []
    reconv: list[Reconvergence] = []
    bounds = sorted(set([0, M - 1] + [int(k) for k in np.nonzero(inp.is_meas)[0]]))
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        ra = ep.record[a]
        if ra >= 0 and meas.usable[ra]:
            st.sig_now = float(meas.pos_sigma[ra])
            st.scale_pos = inp.scale_pos[ra]
            st.scale_att = inp.scale_att[ra]
        _propagate(inp, cfg, st, a, b, out)
        if not inp.is_meas[b]:
            continue
        r = int(ep.record[b])
        groups = measurement_groups(inp, cfg, r, out["pos"][b], out["vel"][b], out["att"][b], dt_aid)
        new = gate_groups(inp, cfg, st, groups, float(ep.t[b]), r, int(rank_of[r]), jumps, gates, steps, reconv)
        infos += new
        _update_and_feedback(inp, cfg, st, groups, new, b, kf, out)
    problems = list(inp.problems)
    _summarise(problems, infos, steps, reconv, cfg, source)
    return FilterRun(ep, cfg, lay, out["pos"], out["vel"], out["att"], out["bias"], out["x_post"], out["P_post"],
                     out["x_prior"], out["Phi"], out["Q"], out["corrections"],
                     np.asarray(out["upd_idx"], dtype=np.int64), np.asarray(out["upd_P"]).reshape(-1, nx, nx),
                     infos, problems, source, steps, reconv, (inp.scale_pos, inp.scale_att))


def _correct_all(run: FilterRun, dx: np.ndarray, P: np.ndarray) -> NavSolution:
    """Nominal solution corrected by per-epoch error estimates dx (M, nx) (vectorised _apply_correction)."""
    s = position_scale(run.pos[:, 0], run.pos[:, 2])
    pos = run.pos - dx[:, POS] / s
    vel = run.vel - dx[:, VEL]
    a = dx[:, ATT]
    ang = np.linalg.norm(a, axis=-1)
    K = skew(-a)
    safe = np.where(ang > 1e-12, ang, 1.0)
    s1 = np.where(ang > 1e-12, np.sin(ang) / safe, 1.0)
    c1 = np.where(ang > 1e-12, (1 - np.cos(ang)) / safe**2, 0.5)
    Rm = np.eye(3) + s1[:, None, None] * K + c1[:, None, None] * (K @ K)
    C = Rm @ run.C_b_n
    bias = run.bias + np.concatenate([dx[:, BA], dx[:, BG]], axis=1)
    return NavSolution(run.epochs.t, pos, vel, C, bias, P)


def filter_solution(run: FilterRun) -> NavSolution:
    """The forward filter's solution per epoch (open loop: INS minus the carried error state)."""
    return _correct_all(run, run.x_post, run.P_post)


def smoother_solution(run: FilterRun, cov_epochs: np.ndarray | None = None) -> NavSolution:
    """The fixed-interval RTS-smoothed solution per epoch (resets of a closed-loop run accounted for).

    cov_epochs: epochs where the smoothed covariance is needed (NaN elsewhere); default all.
    """
    xs, Ps = rts_smooth(run.x_post, run.P_post, run.Phi, run.x_prior, run.updates, run.P_prior_updates,
                        run.corrections, cov_epochs)
    return _correct_all(run, xs, Ps)


