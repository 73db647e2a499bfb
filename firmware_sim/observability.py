"""Observability of the thesis' models (section 2.4), numerically, along a trajectory.

For the 6-state model x = [v_N, v_E, v_D, phi, theta, psi] linearised on the true trajectory (``A_k`` of
eq. 3.13 from :func:`firmware_sim.filters.ekf.transition`) and the measurement Jacobian of a sensor setup
(GPS: ``C = [I 0]``; magnetometer: ``C = [0, d(R m)/dTheta]``; IMU alone: no measurement), the observability
matrix of a window of ``N`` steps is

    O_k = [C_k; C_{k+1} A_k; C_{k+2} A_{k+1} A_k; ...; C_{k+N-1} A_{k+N-2} ... A_k]

and its rank (singular values above ``1e-7`` of the largest) says how many state directions the window reveals;
the right singular vectors of the vanishing singular values are the unobservable directions. The thesis'
conclusions, which the tool reproduces: with GPS the yaw is unobservable whenever the vehicle does not accelerate
horizontally (straights at constant speed; turns and braking reveal it); with the magnetometer the velocities are
never observable; the IMU alone observes nothing. The filters' covariance tells the same story over time: the
smallest eigenvalue of ``P`` of the EKF run on the same setup.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_sim import simulation
from firmware_sim.filters.ekf import mag_model, transition
from firmware_sim.scenarios import Scenario
from firmware_sim.sensors.bm1422 import BOLOGNA_FIELD_NED
from firmware_sim.units import G0

SETUPS = {"imu-gps": "ekf-gps", "imu-mag": "ekf-mag", "imu": None}
STATE_NAMES = ("vN", "vE", "vD", "roll", "pitch", "yaw")
RANK_TOL = 1e-7


@dataclass
class ObservabilityResult:
    setup: str
    t: np.ndarray  # window start times
    rank: np.ndarray
    unobservable: list[list[str]]  # per window: the states that dominate the null space
    p_t: np.ndarray
    p_min_eig: np.ndarray  # smallest eigenvalue of P (states scaled as in O: angles x g0), over time
    p_att_eig: np.ndarray  # (n, 3) eigenvalues of the attitude block of P, deg^2, over time

    def summary(self) -> dict[str, object]:
        ranks, counts = np.unique(self.rank, return_counts=True)
        share = {int(r): float(c) / len(self.rank) for r, c in zip(ranks, counts)}
        null_states: dict[str, float] = {}
        for states in self.unobservable:
            for s in states:
                null_states[s] = null_states.get(s, 0.0) + 1.0 / len(self.unobservable)
        return {
            "setup": self.setup, "states": 6, "windows": int(len(self.rank)),
            "rank_min": int(self.rank.min()), "rank_median": float(np.median(self.rank)),
            "rank_max": int(self.rank.max()), "rank_share": share,
            "full_rank_share": float(np.mean(self.rank == 6)),
            "unobservable_share": {k: round(v, 3) for k, v in sorted(null_states.items())},
            "p_min_eig_start": float(self.p_min_eig[0]), "p_min_eig_end": float(self.p_min_eig[-1]),
            "p_attitude_eig_deg2_end": [float(v) for v in self.p_att_eig[-1]],
        }


def _measurement(setup: str, x: np.ndarray, m_ned: np.ndarray) -> np.ndarray:
    if setup == "imu-gps":
        return np.hstack((np.eye(3), np.zeros((3, 3))))
    if setup == "imu-mag":
        _, dh = mag_model(float(x[3]), float(x[4]), float(x[5]), m_ned)
        return np.hstack((np.zeros((3, 3)), dh))
    return np.zeros((0, 6))


def observability(scenario: Scenario, setup: str, duration_s: float | None = None, window_s: float = 1.0,
                  hop_s: float = 0.5, dt: float = 0.01, seed: int = 0,
                  m_ned: np.ndarray | None = None) -> ObservabilityResult:
    if setup not in SETUPS:
        raise ValueError(f"unknown setup {setup!r}; known: {', '.join(SETUPS)}")
    m = np.array(BOLOGNA_FIELD_NED if m_ned is None else m_ned, dtype=float)
    duration = duration_s if duration_s is not None else (scenario.duration or 60.0)
    n = int(duration / dt)
    xs = np.empty((n, 6))
    a_list = []
    for k in range(n):
        tr = scenario.sample(k * dt)
        x = np.concatenate((tr.velocity, tr.euler))
        xs[k] = x
        _, a = transition(x, np.asarray(tr.specific_force, float), np.asarray(tr.omega, float), dt, 0, 0)
        a_list.append(a)
    win, hop = int(window_s / dt), max(1, int(hop_s / dt))
    starts = list(range(0, n - win, hop))
    ranks, null = [], []
    # scale the states to comparable sizes (1 m/s ~ 1 deg of roll for a GPS-aided bike), so rank means something
    scale = np.diag([1.0, 1.0, 1.0, G0, G0, G0])
    for s in starts:
        rows = []
        phi = np.eye(6)
        for j in range(s, s + win):
            c = _measurement(setup, xs[j], m)
            if len(c):
                rows.append(c @ phi)
            phi = a_list[j] @ phi
        if not rows:
            ranks.append(0)
            null.append(list(STATE_NAMES))
            continue
        o = np.vstack(rows) @ np.linalg.inv(scale)
        _, sv, vt = np.linalg.svd(o)
        r = int(np.sum(sv > RANK_TOL * sv[0]))
        ranks.append(r)
        basis = vt[r:]
        weight = np.sum(basis ** 2, axis=0) if len(basis) else np.zeros(6)
        null.append([STATE_NAMES[i] for i in range(6) if weight[i] > 0.5])
    p_t, p_eig, p_att = _covariance(scenario, setup, duration, seed, scale)
    return ObservabilityResult(setup, np.array(starts) * dt, np.array(ranks), null, p_t, p_eig, p_att)


def _covariance(scenario: Scenario, setup: str, duration: float, seed: int, scale: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues of the 6-state EKF's P along the run (no bias states, as in the thesis)."""
    from firmware_sim.config import Config

    cfg = Config()
    cfg.set("ekf-bias", 0)
    name = SETUPS[setup] or "ekf-gps"
    node = simulation.make_node(scenario, name, seed=seed, config=cfg)
    assert node.filter is not None
    ekf = node.filter.ekf  # type: ignore[attr-defined]
    if SETUPS[setup] is None:  # IMU alone: the prediction only
        ekf.use_gps = ekf.use_mag = False
    ts, eig, att = [], [], []
    for k in range(int(duration / 0.01)):
        node.scheduler.run_cycle()
        if k % 10 == 0 and ekf.initialised:
            ts.append(k * 0.01)
            eig.append(float(np.linalg.eigvalsh(scale @ ekf.P[:6, :6] @ scale)[0]))
            att.append(np.linalg.eigvalsh(ekf.P[3:6, 3:6]) * (180.0 / np.pi) ** 2)
    return np.array(ts), np.array(eig), np.array(att)
