"""Observability of the thesis' models (section 2.4), numerically, along a trajectory.

The 6-state model of eq. 2.6 (x = [v_N, v_E, v_D, attitude]) with the measurement Jacobian of a sensor setup (GPS:
``C = [I 0]``; magnetometer: ``h = R(Theta) m`` of eq. 2.3; IMU alone: no measurement), linearised on the true
trajectory. The observability matrix of a window of ``N`` steps is

    O_k = [C_k; C_{k+1} A_k; C_{k+2} A_{k+1} A_k; ...; C_{k+N-1} A_{k+N-2} ... A_k]

and its rank (singular values above ``1e-7`` of the largest) says how many state directions the window reveals;
the right singular vectors of the vanishing singular values are the unobservable directions. The windows stacked
(their Gramians summed) say what the whole run reveals (``run_*``): a direction unobservable in some windows only
(the yaw on a straight, the rotation about a sustained acceleration) is revealed by the others, one unobservable in
every window by none. The latter is what the filter's supervisor checks
(:meth:`vimu.firmware_sim.filters.ekf.Ekf.unobservable_attitude_axis`): both report the same axis.

Coordinates: the attitude error is the small world-frame (NED) rotation ``delta = E(Theta) dTheta``
(:func:`vimu.firmware_sim.filters.ekf.world_rotation`), the same system as the Euler angles of eq. 2.6 (E is invertible
away from pitch +-90 deg) with an exact discrete transition: a world-frame attitude error is carried unchanged by
the body rates (``delta_{k+1} = delta_k``), and ``dv_{k+1} = dv_k - dt [C f]x delta_k``; the magnetometer's
``C^T m`` changes by ``C^T [m]x delta``. (Forward Euler on the Euler angles, ``A_k`` of eq. 3.13, leaks singular
values of up to 1e-3 of the largest into the direction that is exactly unobservable, the rotation about the field;
the analysis counted them as information and reported all three angles observable with a single field vector in
half the windows of the ride.)

Each unobservable direction is named by what it moves: ``vN``/``vE``/``vD`` (weight over 0.5), ``yaw`` (a rotation
about the vertical, weight over 0.5), and ``inclination`` whenever the attitude null space holds a rotation whose
horizontal part exceeds :data:`vimu.firmware_sim.filters.ekf.INCLINATION_SHARE_MIN`: the vertical in body axes can then
be wrong without any measurement telling. The thesis' conclusions, which the tool reproduces: with GPS the yaw is
unobservable whenever the vehicle does not accelerate horizontally (straights at constant speed; turns and braking
reveal it); with the magnetometer the velocities are never observable and neither is the rotation about the field,
which is mostly heading but tilts the vertical by ``|m_h| / |m|`` of its angle (0.51 at Bologna), so the inclination
is unobservable; the IMU alone observes nothing.

The filter's covariance tells the same story over time: the EKF of the setup, at its default configuration (the
node's, with its bias states), run on the same trajectory: the eigenvalues of ``P``, its roll and inclination
variance (:func:`vimu.firmware_sim.filters.ekf.inclination_variance`) and its variance along the run's unobservable
axis, and what the node's supervisor made of it (:mod:`vimu.firmware_sim.filters.supervisor`: fallback share,
entries, reason).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vimu.analysis import simulation
from vimu.firmware_sim.filters.ekf import INCLINATION_SHARE_MIN, body_to_ned, inclination_variance, world_rotation
from vimu.firmware_sim.scenarios import Scenario
from vimu.firmware_sim.sensors.bm1422 import BOLOGNA_FIELD_NED
from vimu.firmware_sim.units import G0

SETUPS = {"imu-gps": "ekf-gps", "imu-mag": "ekf-mag", "imu": None}
STATE_NAMES = ("vN", "vE", "vD", "rotN", "rotE", "rotD")
DIRECTION_NAMES = ("vN", "vE", "vD", "inclination", "yaw")
RANK_TOL = 1e-7


@dataclass
class ObservabilityResult:
    """What one setup's measurements can see along a run: the rank and null space of the observability matrix
    per window and over the whole run, beside the EKF's covariance ``P`` over time and the node's fallback."""

    setup: str
    t: np.ndarray  # window start times
    rank: np.ndarray
    unobservable: list[list[str]]  # per window: what the null space moves (DIRECTION_NAMES)
    axes: list[np.ndarray | None]  # per window: the unobservable attitude axis (NED) when it is one axis
    run_rank: int  # the windows together (the whole run)
    run_unobservable: list[str]
    run_axis: np.ndarray | None
    p_t: np.ndarray
    p_min_eig: np.ndarray  # smallest eigenvalue of P (states scaled as in O: angles x g0), over time
    p_att_eig: np.ndarray  # (n, 3) eigenvalues of the attitude block of P, deg^2, over time
    p_roll_var: np.ndarray  # the filter's roll variance P[3, 3], deg^2, over time
    p_incl_var: np.ndarray  # the filter's inclination variance, deg^2, over time
    p_axis_var: np.ndarray  # the filter's variance along the analysis' unobservable axis (nan: none), deg^2
    supervisor: dict[str, object]  # the node's fallback over the run: share, entries, last reason

    def summary(self) -> dict[str, object]:
        ranks, counts = np.unique(self.rank, return_counts=True)
        share = {int(r): float(c) / len(self.rank) for r, c in zip(ranks, counts)}
        null_states: dict[str, float] = {}
        for states in self.unobservable:
            for s in states:
                null_states[s] = null_states.get(s, 0.0) + 1.0 / len(self.unobservable)
        axis = self.run_axis
        return {
            "setup": self.setup, "states": 6, "windows": int(len(self.rank)),
            "rank_min": int(self.rank.min()), "rank_median": float(np.median(self.rank)),
            "rank_max": int(self.rank.max()), "rank_share": share,
            "full_rank_share": float(np.mean(self.rank == 6)),
            "unobservable_share": {k: round(v, 3) for k, v in sorted(null_states.items())},
            "inclination_observable_share": float(np.mean(["inclination" not in u for u in self.unobservable])),
            "run_rank": self.run_rank, "run_unobservable": list(self.run_unobservable),
            "run_unobservable_axis_ned": None if axis is None else [round(float(v), 4) for v in axis],
            "p_min_eig_start": float(self.p_min_eig[0]), "p_min_eig_end": float(self.p_min_eig[-1]),
            "p_attitude_eig_deg2_end": [float(v) for v in self.p_att_eig[-1]],
            "p_roll_var_deg2_end": float(self.p_roll_var[-1]),
            "p_inclination_var_deg2_end": float(self.p_incl_var[-1]),
            "p_unobservable_axis_var_deg2_end": None if not np.isfinite(self.p_axis_var[-1])
            else float(self.p_axis_var[-1]),
            "filter": self.supervisor,
        }


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _measurement(setup: str, c: np.ndarray, m_ned: np.ndarray) -> np.ndarray:
    """The setup's measurement Jacobian in [dv, delta] (``c``: body -> NED on the trajectory)."""
    if setup == "imu-gps":
        return np.hstack((np.eye(3), np.zeros((3, 3))))
    if setup == "imu-mag":  # h = C^T m; C' = Exp(delta) C: dh = C^T [m]x delta
        return np.hstack((np.zeros((3, 3)), c.T @ _skew(m_ned)))
    return np.zeros((0, 6))


def _transition(c: np.ndarray, f: np.ndarray, dt: float) -> np.ndarray:
    """A_k in [dv, delta]: ``dv += -dt [C f]x delta``, ``delta`` unchanged."""
    a = np.eye(6)
    a[0:3, 3:6] = -dt * _skew(c @ f)
    return a


def _name_null(basis: np.ndarray) -> tuple[list[str], np.ndarray | None]:
    """What a null-space basis (rows, [dv, delta]) moves, and its attitude axis when the attitude part is one axis."""
    if not len(basis):
        return [], None
    weight = np.sum(basis ** 2, axis=0)
    names = [STATE_NAMES[i] for i in range(3) if weight[i] > 0.5]
    att = basis[:, 3:6]
    u, sv, vt = np.linalg.svd(att, full_matrices=False)
    dirs = vt[sv > 0.5]  # attitude directions of the null space (unit rows)
    if weight[5] > 0.5:
        names.append("yaw")
    if len(dirs) and np.linalg.svd(dirs[:, 0:2], compute_uv=False)[0] > INCLINATION_SHARE_MIN:
        names.insert(3, "inclination")
    axis = None
    if len(dirs) == 1:
        axis = dirs[0] if dirs[0][2] >= 0.0 else -dirs[0]
    return names, axis


def observability(scenario: Scenario, setup: str, duration_s: float | None = None, window_s: float = 1.0,
                  hop_s: float = 0.5, dt: float = 0.01, seed: int = 0,
                  m_ned: np.ndarray | None = None) -> ObservabilityResult:
    if setup not in SETUPS:
        raise ValueError(f"unknown setup {setup!r}; known: {', '.join(SETUPS)}")
    m = np.array(BOLOGNA_FIELD_NED if m_ned is None else m_ned, dtype=float)
    duration = duration_s if duration_s is not None else (scenario.duration or 60.0)
    n = int(duration / dt)
    cs = []
    a_list = []
    for k in range(n):
        tr = scenario.sample(k * dt)
        c = body_to_ned(*(float(v) for v in tr.euler))
        cs.append(c)
        a_list.append(_transition(c, np.asarray(tr.specific_force, float), dt))
    win, hop = int(window_s / dt), max(1, int(hop_s / dt))
    starts = list(range(0, n - win, hop))
    ranks: list[int] = []
    null: list[list[str]] = []
    axes: list[np.ndarray | None] = []
    gram = np.zeros((6, 6))  # the windows together: what the whole run reveals
    # scale the states to comparable sizes (1 m/s ~ 1 deg of roll for a GPS-aided bike), so rank means something
    scale = np.diag([1.0, 1.0, 1.0, G0, G0, G0])
    for s in starts:
        rows = []
        phi = np.eye(6)
        for j in range(s, s + win):
            c = _measurement(setup, cs[j], m)
            if len(c):
                rows.append(c @ phi)
            phi = a_list[j] @ phi
        if not rows:
            ranks.append(0)
            null.append(list(DIRECTION_NAMES))
            axes.append(None)
            continue
        o = np.vstack(rows) @ np.linalg.inv(scale)
        gram += o.T @ o
        _, sv, vt = np.linalg.svd(o)
        r = int(np.sum(sv > RANK_TOL * sv[0]))
        ranks.append(r)
        names, axis = _name_null(vt[r:])
        null.append(names)
        axes.append(axis)
    ev, evec = np.linalg.eigh(gram)  # singular values of the stacked O are the square roots
    sv_run = np.sqrt(np.clip(ev[::-1], 0.0, None))
    r_run = int(np.sum(sv_run > RANK_TOL * sv_run[0])) if sv_run[0] > 0 else 0
    run_names, run_axis = _name_null(evec[:, ::-1][:, r_run:].T) if r_run < 6 else ([], None)
    cov = _covariance(scenario, setup, duration, seed, scale, run_axis)
    return ObservabilityResult(setup, np.array(starts) * dt, np.array(ranks), null, axes, r_run, run_names, run_axis,
                               *cov)


def _covariance(scenario: Scenario, setup: str, duration: float, seed: int, scale: np.ndarray,
                axis: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, object]]:
    """The setup's EKF at the node's default configuration along the run: eigenvalues of P, its roll and inclination
    variance, its variance along ``axis`` (the analysis' unobservable attitude axis, NED), the supervisor's verdict."""
    name = SETUPS[setup] or "ekf-gps"
    node = simulation.make_node(scenario, name, seed=seed)
    sup = node.filter
    assert sup is not None
    ekf = sup.ekf  # type: ignore[attr-defined]
    if SETUPS[setup] is None:  # IMU alone: the prediction only
        ekf.use_gps = ekf.use_mag = False
    ts, eig, att, roll, incl, along = [], [], [], [], [], []
    fb = 0
    k_all = int(duration / 0.01)
    for k in range(k_all):
        node.scheduler.run_cycle()
        fb += bool(sup.fallback)  # type: ignore[attr-defined]
        if k % 10 == 0 and ekf.initialised:
            ts.append(k * 0.01)
            p6 = ekf.P[:6, :6]
            eig.append(float(np.linalg.eigvalsh(scale @ p6 @ scale)[0]))
            att.append(np.linalg.eigvalsh(p6[3:6, 3:6]) * (180.0 / np.pi) ** 2)
            roll.append(float(p6[3, 3]) * (180.0 / np.pi) ** 2)
            incl.append(inclination_variance(p6[3:6, 3:6], float(ekf.x[4])) * (180.0 / np.pi) ** 2)
            if axis is None:
                along.append(float("nan"))
            else:
                e = world_rotation(float(ekf.x[3]), float(ekf.x[4]), float(ekf.x[5]))
                along.append(float(axis @ e @ p6[3:6, 3:6] @ e.T @ axis) * (180.0 / np.pi) ** 2)
    t_end = k_all * 0.01
    filt_axis = ekf.unobservable_attitude_axis(t_end, sup.timeout_s)  # type: ignore[attr-defined]
    verdict: dict[str, object] = {
        "name": name, "fallback_share": fb / max(1, k_all), "fallbacks": int(sup.fallbacks),  # type: ignore[attr-defined]
        "reason": sup.reason,  # type: ignore[attr-defined]
        "inclination_observable": bool(ekf.inclination_observable(t_end, sup.timeout_s)),  # type: ignore[attr-defined]
        # None: every direction seen; "all": no correction at all
        "unobservable_axis_ned": None if filt_axis is None else "all" if not np.isfinite(filt_axis).all()
        else [round(float(v), 4) for v in filt_axis],
    }
    return (np.array(ts), np.array(eig), np.array(att), np.array(roll), np.array(incl), np.array(along), verdict)
