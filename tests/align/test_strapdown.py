"""Batched strapdown: chunk-proof and exact on the simulator's motion."""
import numpy as np

from align import earth
from align.rotations import mat_from_quat, unskew
from align.simulator import Scenario, Simulator
from align.strapdown import Strapdown


def _truth_mat_ib(sim, t):
    """C_b^i with i = e frozen at t = 0."""
    w = earth.RATE * t
    mat_ie = np.array([[np.cos(w), -np.sin(w), 0], [np.sin(w), np.cos(w), 0], [0, 0, 1]])
    return mat_ie @ sim.mat_eb(np.array([t]))[0]


def test_chunking_does_not_change_the_result():
    sim = Simulator(Scenario(), 1)
    imu = sim.imu(0.0, 5.0)
    one = Strapdown()
    q1, dv1 = one.process(imu.dtheta_s, imu.dv_s)
    many = Strapdown()
    cuts = [0, 1, 37, 200, 201, 640, 1000]
    parts = [many.process(imu.dtheta_s[a:b], imu.dv_s[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]
    np.testing.assert_allclose(np.concatenate([p[0] for p in parts]), q1, atol=1e-14)
    np.testing.assert_allclose(np.concatenate([p[1] for p in parts]), dv1, atol=1e-15)


def test_rocking_attitude_and_velocity_follow_the_truth():
    sim = Simulator(Scenario().noise_free(), 2)
    imu = sim.imu(0.0, 120.0)
    q0 = Strapdown().q
    strap = Strapdown(q0)
    from align.rotations import quat_from_mat
    strap.reset(quat_from_mat(_truth_mat_ib(sim, 0.0)))
    _, dv_i = strap.process(imu.dtheta_s, imu.dv_s)
    err = unskew(mat_from_quat(strap.q) @ _truth_mat_ib(sim, 120.0).T)
    assert np.degrees(np.linalg.norm(err)) < 1e-6
    # specific-force integral in i equals -int g^i + velocity change (here: the sway terms)
    from align.coarse import reference_integrals
    v_ref, _ = reference_integrals(np.array([120.0]), np.radians(85.0), np.radians(10.0))
    pos, vel, _ = sim.displacement_G(np.array([0.0, 120.0]))
    mat_iG = [_truth_mat_ib(sim, t) @ sim.mat_Gb(np.array([t]))[0].T for t in (0.0, 120.0)]
    dv_sway = mat_iG[1] @ vel[1] - mat_iG[0] @ vel[0]
    np.testing.assert_allclose(dv_i.sum(axis=0), v_ref[0] + dv_sway, atol=2e-5)


def test_scalar_attitude_propagation_matches_the_batched_strapdown():
    from align.strapdown import propagate_attitude
    imu = Simulator(Scenario(), 3).imu(0.0, 3.0)
    strap = Strapdown()
    strap.process(imu.dtheta_s[:100], imu.dv_s[:100])
    q0, prev = strap.q.copy(), strap.last_dtheta
    strap.process(imu.dtheta_s[100:], imu.dv_s[100:])
    q, _ = propagate_attitude(q0, prev, imu.dtheta_s[100:].tolist())
    np.testing.assert_allclose(q, strap.q, atol=1e-14)
    # grouping does not matter: sample by sample gives the same bits as all at once
    q_a, p_a = q0, prev
    for row in imu.dtheta_s[100:].tolist():
        q_a, p_a = propagate_attitude(q_a, p_a, [row])
    np.testing.assert_allclose(q_a, q, atol=1e-15)
