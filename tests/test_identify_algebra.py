"""The structured filter updates equal plain dense references written independently."""
import numpy as np
import pytest

from elastomap.stages.identify import dense_reference as ref
from elastomap.stages.identify.ekf import ekf_predict, ekf_update
from elastomap.stages.identify.linalg import ExistenceError
from elastomap.stages.identify.npfsi import npfsi_predict, npfsi_update


def random_system(rng, nx=6, ne=3):
    n = nx + ne
    A = rng.standard_normal((n, n))
    P = A @ A.T + n * np.eye(n)
    Jx = np.eye(nx) + 0.3 * rng.standard_normal((nx, nx))
    Jt = rng.standard_normal((nx, ne))
    Phi = np.block([[Jx, Jt], [np.zeros((ne, nx)), np.eye(ne)]])
    return P, Jx, Jt, Phi


def test_ekf_block_update_equals_dense_joseph_form():
    rng = np.random.default_rng(0)
    nx, ne = 6, 3
    P, Jx, Jt, Phi = random_system(rng, nx, ne)
    z = rng.standard_normal(nx + ne)
    x_pred = rng.standard_normal(nx)
    y = rng.standard_normal(nx)
    R = rng.uniform(0.5, 2, nx)
    Qx = rng.uniform(0.1, 0.3, nx)
    z_ref, P_ref = ref.ekf_step(z, P, Phi, x_pred, y, R, Qx)
    Pm = ekf_predict(P, Jx, Jt, Qx)
    z_new, P_new = ekf_update(np.concatenate([x_pred, z[nx:]]), Pm, y, R)
    np.testing.assert_allclose(z_new, z_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P_new, P_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(P_new, P_new.T)


@pytest.mark.parametrize("q_form,weight", [("information", 1 / 9), ("fixed", 0.05)])
def test_npfsi_information_form_equals_covariance_form_over_many_steps(q_form, weight):
    rng = np.random.default_rng(1)
    nx, ne = 6, 3
    P, Jx, Jt, Phi = random_system(rng, nx, ne)
    R = rng.uniform(0.5, 2, nx)
    W = rng.uniform(0.1, 0.3, nx)
    z_info = z_cov = rng.standard_normal(nx + ne)
    Sigma = np.linalg.inv(P)
    P_cov = P
    for _ in range(8):
        y = rng.standard_normal(nx)
        z_info, Sigma_post, _ = npfsi_update(z_info, Sigma, y, 1 / R, weight, q_form=q_form)
        z_cov, P_post, existence = ref.hinf_update(z_cov, P_cov, y, R, weight, q_form=q_form)
        assert existence > 0
        np.testing.assert_allclose(z_info, z_cov, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(np.linalg.inv(Sigma_post), P_post, rtol=1e-9, atol=1e-10)
        lu_inverse = lambda X: np.linalg.solve(Jx.T, X.T).T  # noqa: E731
        Sigma = npfsi_predict(Sigma_post, Jt, 1 / W, lu_inverse)
        P_cov = ref.hinf_predict(P_post, Phi, W)
        z_info = Phi @ z_info
        z_cov = Phi @ z_cov
        np.testing.assert_allclose(np.linalg.inv(Sigma), P_cov, rtol=1e-9, atol=1e-10)


def test_npfsi_reports_the_existence_condition_failing_exactly_when_sigma_is_indefinite():
    rng = np.random.default_rng(2)
    nx, ne = 4, 2
    P, *_ = random_system(rng, nx, ne)
    R = np.ones(nx)
    z = np.zeros(nx + ne)
    y = np.ones(nx)
    marginal_information = np.linalg.eigvalsh(np.linalg.inv(np.linalg.inv(np.linalg.inv(P) + np.diag(np.r_[1 / R, 0, 0]))[nx:, nx:]))
    too_much = 1.01 * marginal_information.max()  # subtracting more than the information there is
    _, _, existence = ref.hinf_update(z, P, y, R, too_much, q_form="fixed")
    assert existence < 0
    with pytest.raises(ExistenceError):
        npfsi_update(z, np.linalg.inv(P), y, 1 / R, too_much, q_form="fixed")
    safe = 0.5 * marginal_information.min()
    _, _, existence = ref.hinf_update(z, P, y, R, safe, q_form="fixed")
    assert existence > 0
    npfsi_update(z, np.linalg.inv(P), y, 1 / R, safe, q_form="fixed")


def test_npfsi_tends_to_the_kalman_filter_as_gamma_grows():
    rng = np.random.default_rng(3)
    nx, ne = 5, 2
    P, Jx, Jt, Phi = random_system(rng, nx, ne)
    R = rng.uniform(0.5, 2, nx)
    z = rng.standard_normal(nx + ne)
    y = rng.standard_normal(nx)
    z_kf, P_kf = ref.ekf_step(z, P, np.eye(nx + ne), z[:nx], y, R, np.zeros(nx))
    z_h, Sigma, _ = npfsi_update(z, np.linalg.inv(P), y, 1 / R, 1e-12, q_form="fixed")
    np.testing.assert_allclose(z_h, z_kf, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.linalg.inv(Sigma), P_kf, rtol=1e-8, atol=1e-10)


def test_fsdi_step_equals_dense_reference():
    from elastomap.stages.identify.fsdi import fsdi_step

    rng = np.random.default_rng(4)
    ne = 4
    Sigma = np.eye(ne)
    theta = np.full(ne, 75.0)
    J = rng.standard_normal((7, ne))
    r = rng.standard_normal(7)
    S1, t1 = fsdi_step(Sigma, theta, J, r, 3.0)
    S2, t2 = ref.fsdi_step(Sigma, theta, J, r, 3.0)
    np.testing.assert_allclose(t1, t2, rtol=1e-12)
    np.testing.assert_allclose(S1, S2, rtol=1e-12)


def test_a_motion_block_without_definiteness_fails_the_existence_condition_not_with_a_raw_linalg_error():
    """With --process-std 0 the states' information block can lose definiteness; the NPFSI update must
    report the existence condition's failure (which the filter turns into FAILED), not crash."""
    nx, ne = 4, 2
    Sigma = np.eye(nx + ne)
    Sigma[1, 1] = -1e-3  # the motion block indefinite
    with pytest.raises(ExistenceError):
        npfsi_update(np.zeros(nx + ne), Sigma, np.zeros(nx), np.ones(nx), 0.5)
