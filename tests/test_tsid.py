"""TSID (section III-E): kinematics vs MuJoCo C, QP solutions vs MuJoCo C inverse dynamics, and
closed-loop standing / stepping in MJX with the batched QP solver (mjx_loco.qp)."""
import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from mujoco import mjx

from mjx_loco import robot
from mjx_loco.common import UsageError
from mjx_loco.control import trajectories as TR
from mjx_loco.control import tsid as T
from mjx_loco.qp import controller_qps, solve

CFG = T.TSIDConfig(contact_mode="hard")   # the paper's hard stance rows; test_soft_contact_mode covers "soft"
STANCES = {"double": (1.0, 1.0), "left": (1.0, 0.0), "flight": (0.0, 0.0)}


class Setup:
    def __init__(self, closed):
        self.m = robot.load_model(closed_chain=closed)
        self.info = robot.robot_info(self.m)
        self.tm = T.make_tsid_model(self.m, self.info)
        self.mx = mjx.put_model(self.m)
        # The MJX stages and the QP assembly are separate programs: every TSIDConfig variant below
        # reuses the one compile of fwd_position + fwd_velocity (the costly part on the CPU).
        self.prep = jax.jit(lambda dx: mjx.fwd_velocity(self.mx, mjx.fwd_position(self.mx, dx)))
        self._builders = {}

    def builder(self, cfg):
        """(dx, refs, stance) -> (qp, aux) of build_qp under cfg, dx after the position and velocity stages."""
        if cfg not in self._builders:
            self._builders[cfg] = jax.jit(lambda dx, refs, stance: T.build_qp(self.tm, cfg, self.mx, dx, refs, stance))
        return self._builders[cfg]

    def build(self, dx, refs, stance):
        dx = self.prep(dx)
        qp, aux = self.builder(CFG)(dx, refs, stance)
        return qp, aux, dx

    def random_state(self, seed):
        """A state near the crouch in floor contact; loops closed in position and velocity."""
        return controller_qps.random_state(self.m, self.info, seed)


@pytest.fixture(scope="module", params=[False, True], ids=["open", "closed"])
def setup(request):
    return Setup(request.param)


def _c_jacobians(m, d, info):
    """Contact-point and foot Jacobians, Jdot qd and the loop-closure rows from MuJoCo C."""
    Jc, dJc = [], []
    for k in range(2):
        for s in info.contact_sites[k]:
            j, jd = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jacSite(m, d, j, None, s)
            mujoco.mj_jacDot(m, d, jd, None, d.site_xpos[s], m.site_bodyid[s])
            Jc.append(j), dJc.append(jd @ d.qvel)
    Jf, dJf = [], []
    for k in range(2):
        s = info.foot_sites[k]
        jp, jr, dp, dr = (np.zeros((3, m.nv)) for _ in range(4))
        mujoco.mj_jac(m, d, jp, jr, d.site_xpos[s], m.site_bodyid[s])
        mujoco.mj_jacDot(m, d, dp, dr, d.site_xpos[s], m.site_bodyid[s])
        Jf.append(np.concatenate([jr, jp])), dJf.append(np.concatenate([dr, dp]) @ d.qvel)
    N = d.efc_J.reshape(d.nefc, m.nv)[:d.ne]
    return np.concatenate(Jc), np.concatenate(dJc), np.stack(Jf), np.stack(dJf), N


def test_kinematics_match_mujoco_c(setup):
    """Jacobians and Jdot qd (MJX cdof_dot route) against mj_jac / mj_jacDot, and against jax.jvp
    of the kinematics (autodiff route)."""
    S = setup
    d, refs = S.random_state(0)
    _, aux, dx = S.build(mjx.put_data(S.m, d), refs, jnp.ones(2))
    kin = aux.kin
    Jc, dJc, Jf, dJf, N = _c_jacobians(S.m, d, S.info)
    np.testing.assert_allclose(np.asarray(kin.J_point).reshape(-1, S.m.nv), Jc, atol=2e-5)
    np.testing.assert_allclose(np.asarray(kin.J_foot), Jf, atol=2e-5)
    np.testing.assert_allclose(np.asarray(kin.dJ_foot), dJf, atol=2e-4, rtol=1e-4)
    if S.info.closed_chain:
        # loop-closure rows = MuJoCo's connect rows; the projector spans their rank-2 range
        np.testing.assert_allclose(np.asarray(kin.N), N, atol=2e-5)
        Pr = np.asarray(kin.loop_proj)
        for e in range(S.info.n_connect):
            Ne = N[3 * e:3 * e + 3]
            assert np.linalg.matrix_rank(Ne, tol=1e-6) == 2
            np.testing.assert_allclose(Pr[e] @ Ne, Ne, atol=2e-5)
            np.testing.assert_allclose(np.trace(Pr[e]), 2.0, atol=1e-4)
    # autodiff reference for one contact point of each foot (open chain only: the same code path,
    # and one compile of the autodiffed kinematics less)
    if S.info.closed_chain:
        return
    sites = [S.info.contact_sites[k][0] for k in range(2)]

    @jax.jit
    def autodiff(dd):
        return jnp.stack([T.point_bias_acc_autodiff(S.mx, dd, int(S.m.site_bodyid[s]),
                                                    jnp.asarray(S.m.site_pos[s]), S.tm) for s in sites])

    ad = np.asarray(autodiff(dx))
    for k in range(2):
        np.testing.assert_allclose(ad[k], dJc[3 * 4 * k:3 * 4 * k + 3], atol=2e-4, rtol=1e-4)


def _osqp(qp):
    P, q, A, l, u = (np.asarray(a, np.float64) for a in qp)
    s = osqp.OSQP()
    s.setup(sp.csc_matrix(np.triu(P)), q, sp.csc_matrix(A), l, u, eps_abs=1e-9, eps_rel=1e-9,
            max_iter=200000, polishing=True, verbose=False)
    r = s.solve()
    assert r.info.status == "solved", r.info.status
    return r.x


def _check_against_c(S, d, qp, aux, x, stance, tol_dyn, tol_acc, tol_ineq):
    m, info = S.m, S.info
    xj = jnp.asarray(x, jnp.float32)
    qdd, f, lam = T.unpack(S.tm, CFG, xj, aux)
    lam = np.asarray(lam)
    qdd, f = np.asarray(qdd, np.float64), np.asarray(f, np.float64)
    tau = np.asarray(T.torques(aux, xj), np.float64)
    Jc, dJc, Jf, dJf, N = _c_jacobians(m, d, info)
    # MuJoCo C inverse dynamics with constraints off: qfrc_inverse = M qdd + bias - passive
    m2 = copy.copy(m)
    m2.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    d2 = copy.copy(d)
    d2.qacc[:] = qdd
    mujoco.mj_inverse(m2, d2)
    B = np.zeros((m.nv, m.nu))
    B[list(info.actuator_dofs), np.arange(m.nu)] = 1.0
    rhs = B @ tau + Jc.T @ f.reshape(-1) + (N.T @ lam if info.closed_chain else 0.0)
    np.testing.assert_allclose(d2.qfrc_inverse, rhs, atol=tol_dyn)
    # stance feet: zero spatial acceleration; swing feet: no force
    for k in range(2):
        fk = f[4 * k:4 * k + 4]
        if stance[k]:
            np.testing.assert_allclose(Jf[k] @ qdd + dJf[k], 0.0, atol=tol_acc)
            R = d.xmat[info.foot_bodies[k]].reshape(3, 3)
            fl = fk @ R                                          # foot-frame components
            assert (np.abs(fl[:, :2]).max(1) <= CFG.mu * fl[:, 2] + tol_ineq).all()
            assert (fl[:, 2] >= -tol_ineq).all() and (fl[:, 2] <= CFG.f_max + tol_ineq).all()
        else:
            np.testing.assert_allclose(fk, 0.0, atol=tol_ineq)
    if info.closed_chain:
        for e in range(m.neq):   # loop closure N qdd + Ndot qd = Baumgarte terms (0 here: loop closed)
            b1, b2 = m.eq_obj1id[e], m.eq_obj2id[e]
            p1 = d.xpos[b1] + d.xmat[b1].reshape(3, 3) @ m.eq_data[e, 0:3]
            p2 = d.xpos[b2] + d.xmat[b2].reshape(3, 3) @ m.eq_data[e, 3:6]
            j1, j2 = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jacDot(m, d, j1, None, p1, b1)
            mujoco.mj_jacDot(m, d, j2, None, p2, b2)
            np.testing.assert_allclose(N[3 * e:3 * e + 3] @ qdd + (j1 - j2) @ d.qvel, 0.0, atol=tol_acc)
    assert (np.abs(tau) <= np.array(info.torque_limits) + tol_ineq).all()
    return tau


@pytest.mark.parametrize("stance_name", list(STANCES))
def test_qp_solution_satisfies_mujoco_inverse_dynamics(setup, stance_name):
    """On random states, (qdd, f, lambda, tau) of the QP satisfy MuJoCo C's inverse dynamics and the
    constraints: with OSQP at 1e-9 (assembly check) and with mjx_loco.qp at its own tolerance."""
    S = setup
    stance = STANCES[stance_name]
    for seed in (1, 2):
        d, refs = S.random_state(seed)
        qp, aux, _ = S.build(mjx.put_data(S.m, d), refs, jnp.array(stance))
        n, mrows = S.tm.n_vars(CFG), S.tm.rows(CFG)
        assert qp.P.shape == (n, n) and qp.A.shape == (mrows, n)
        x = _osqp(qp)
        _check_against_c(S, d, qp, aux, x, stance, tol_dyn=2e-3, tol_acc=1e-4, tol_ineq=1e-3)
        sol = solve(*qp)     # the batched ADMM, cold, default settings (jitted inside)
        assert bool(sol.ok)
        # scale the check by what the solver reports (its primal residual, N or m/s^2 rows)
        tol = 10 * float(sol.prim_res) + 1e-3
        _check_against_c(S, d, qp, aux, np.asarray(sol.x), stance, tol_dyn=tol + 2e-3, tol_acc=tol,
                         tol_ineq=tol * CFG.force_scale)


# ------------------------------------------------------------------------------- closed loop

WARM = T.controller_qp_settings()


def _closed_loop(S, n_stand, n_steps, kicks):
    """Run TSID in the loop in MJX (one QP per 1 ms step, warm-started): n_stand steps of double
    support after a pelvis kick (the last SHIFT of them shifting the weight over the left foot),
    then n_steps of stepping in place. One compile, one run per kick. Returns per kick the per-step
    traces (stand, step)."""
    m, info, tm, mx = S.m, S.info, S.tm, S.mx
    d = mujoco.MjData(m)
    d.qpos[:] = info.key(robot.KEY_CROUCH)
    d.qpos[2] -= 0.001
    mujoco.mj_forward(m, d)
    feet0 = d.site_xpos[list(info.foot_sites)].copy()
    refs0 = T.TSIDRefs.standing(info, robot.CROUCH_HEIGHT, foot_pos=feet0)
    scfg = TR.SwingConfig()
    omega = np.sqrt(9.81 / 0.87)
    b = 0.18 / (1 + np.exp(omega * scfg.step_duration))   # LIP period-2 lateral offset
    split = lambda r: (r[0], r[1:])                        # noqa: E731

    def stand_refs(dx, k):
        # plain standing (kick recovery), then a weight shift over (left foot - b) during the last
        # SHIFT steps, before stepping
        vy = 5.0 * (feet0[0, 1] - b - dx.qpos[1]) * (k >= n_stand - SHIFT)
        return refs0.replace(base_vel=jnp.array([0.0, 1.0, 0.0]) * vy)

    @jax.jit
    def run(dx):
        _, (sol, _) = split(T.tsid_step(tm, CFG, mx, mjx.fwd_velocity(mx, mjx.fwd_position(mx, dx)),
                                        stand_refs(dx, 0), jnp.ones(2), None, T.reset_qp_settings()))

        def stand(c, k):
            dx, sol = c
            dx, (sol, out) = T.controlled_step(
                mx, dx, lambda dd: split(T.tsid_step(tm, CFG, mx, dd, stand_refs(dx, k), jnp.ones(2), sol, WARM)))
            return (dx, sol), (dx.qpos[:3], dx.qpos[3:7], out.prim_res, jnp.zeros((), jnp.int32),
                               jnp.zeros(3), jnp.zeros(3))

        def walk(c, _):
            dx, sol, g = c
            fn = T.foot_normal_forces(tm, mx, dx)
            feet = dx.site_xpos[np.array(info.foot_sites)]
            g, _ = TR.update_gait(g, feet, fn[1 - g.stance] > 30.0, 0.001, scfg)
            sw = 1 - g.stance
            # capture-point foot placement (a test harness standing in for the planner)
            xi = dx.qpos[:2] + dx.qvel[:2] / omega
            pst = g.stance_pos
            xiT = pst[:2] + (xi - pst[:2]) * jnp.exp(omega * jnp.maximum(scfg.step_duration - g.t_phase, 0.0))
            side = jnp.where(sw == 0, 1.0, -1.0)
            rel = xiT + jnp.array([0.0, side * b]) - pst[:2]
            rel = jnp.array([jnp.clip(rel[0], -0.3, 0.3), side * jnp.clip(side * rel[1], 0.12, 0.4)])
            tgt = jnp.concatenate([pst[:2] + rel, pst[2:]])
            p, v, a = TR.swing_trajectory(g.t_phase, g.swing_start, tgt, jnp.float32(0.06), scfg)
            sel = jnp.eye(2)[sw][:, None]
            refs = refs0.replace(base_pos=jnp.array([0.0, 0.0, robot.CROUCH_HEIGHT]) + pst[2],
                                 base_vel=jnp.concatenate([dx.qvel[:2], jnp.zeros(1)]),  # LIP: xy free
                                 foot_pos=sel * p + (1 - sel) * feet, foot_vel=sel * v, foot_acc=sel * a)
            dx, (sol, out) = T.controlled_step(
                mx, dx, lambda dd: split(T.tsid_step(tm, CFG, mx, dd, refs, jnp.eye(2)[g.stance], sol, WARM)))
            return (dx, sol, g), (dx.qpos[:3], dx.qpos[3:7], out.prim_res, g.steps, p,
                                  dx.site_xpos[np.array(info.foot_sites)][sw])

        (dx, sol), tr1 = jax.lax.scan(stand, (dx, sol), jnp.arange(n_stand))
        g = TR.GaitState.init(0, dx.site_xpos[np.array(info.foot_sites)])
        _, tr2 = jax.lax.scan(walk, (dx, sol, g), None, length=n_steps)
        return tr1, tr2

    dx0 = mjx.put_data(m, d)
    return [jax.tree.map(np.asarray, run(dx0.replace(qvel=dx0.qvel.at[:6].set(jnp.asarray(k, jnp.float32)))))
            for k in kicks]


SHIFT = 600       # weight-shift steps before stepping
N_KICK = 1200     # standing steps after the kick (before the weight shift)


@pytest.fixture(scope="module")
def closed_loop_open():
    """One compile, two runs of 1.2 s standing, 0.6 s weight shift, 1.7 s stepping in place: after a
    pelvis kick (for the standing test) and from rest (for the stepping test)."""
    return _closed_loop(Setup(False), N_KICK + SHIFT, 1700, [np.array([0.3, -0.2, 0.1, 0.3, -0.3, 0.2]), np.zeros(6)])


def _tilt(quat):
    # angle between the pelvis z axis and world z
    w, x, y, z = quat.T
    return np.arccos(np.clip(1 - 2 * (x**2 + y**2), -1, 1))


def test_standing_closed_loop(closed_loop_open):
    """1.2 s of double support under TSID after a kick of the pelvis (0.3 m/s, 0.3 rad/s): the
    robot stays up at the commanded 0.92 m, upright, with small QP residuals once warm."""
    pos, quat, prim, _, _, _ = (a[:N_KICK] for a in closed_loop_open[0][0])
    assert np.isfinite(pos).all()
    assert np.abs(pos[:, 2] - robot.CROUCH_HEIGHT).max() < 0.02
    assert np.abs(pos[-200:, 2] - robot.CROUCH_HEIGHT).max() < 0.005
    assert _tilt(quat).max() < 0.1 and _tilt(quat[-200:]).max() < 0.01
    assert np.median(prim) < 1e-3 and np.percentile(prim[200:], 99) < 2e-2 and prim[-500:].max() < 5e-3


def test_stepping_in_place(closed_loop_open):
    """Stepping in place with swing trajectories (III-D) and a capture-point test planner."""
    pos, quat, prim, steps, ref, swing = closed_loop_open[1][1]
    assert np.isfinite(pos).all()
    assert steps[-1] >= 4
    assert np.abs(pos[:, 2] - robot.CROUCH_HEIGHT).max() < 0.03
    assert _tilt(quat).max() < 0.15
    assert np.median(prim) < 1e-2
    # the swing foot follows its reference (a 6 cm apex) to within a couple of cm
    assert np.abs(swing - ref).max(axis=1).mean() < 0.02
    assert swing[:, 2].max() > 0.04


def test_normal_rows_off_is_the_qp_without_f_max(setup):
    """TSIDConfig.normal_rows=False drops the 0 <= f_n <= f_max rows: m falls by one per contact
    point. With OSQP at 1e-9 on random states (double and single support, default soft rows):
    where no f_max bound is active the optimal cost is the same (the pyramid implies f_n >= 0, and
    its swing-foot equalities still force f = 0); where one is, the QP without it is a relaxation
    (lower cost, f_n above f_max). (Costs, not x: the qdd block has flat directions, so x at
    eps 1e-9 is not unique enough to compare.)"""
    import dataclasses

    S = setup
    off = T.TSIDConfig()
    assert not off.normal_rows                           # the default since session 7
    base = dataclasses.replace(off, normal_rows=True)
    assert S.tm.rows(off) == S.tm.rows(base) - S.tm.n_points

    def builder(cfg):
        return lambda dx, refs, stance: S.builder(cfg)(S.prep(dx), refs, stance)

    def cost(qp, x):
        P, q = np.asarray(qp.P, np.float64), np.asarray(qp.q, np.float64)
        return 0.5 * x @ P @ x + q @ x

    b_on, b_off = builder(base), builder(off)
    per_foot = len(S.info.contact_sites[0])
    f_max_active = []
    for seed, stance in ((1, (1.0, 1.0)), (2, (1.0, 0.0)), (3, (0.0, 1.0))):
        d, refs = S.random_state(seed)
        dx = mjx.put_data(S.m, d)
        (q_on, _), (q_off, a_off) = b_on(dx, refs, jnp.array(stance)), b_off(dx, refs, jnp.array(stance))
        assert q_off.A.shape == (S.tm.rows(off), S.tm.n_vars(off))
        x_on, x_off = _osqp(q_on), _osqp(q_off)
        c_on, c_off = cost(q_on, x_on), cost(q_off, x_off)
        assert c_off <= c_on + 1e-6 * abs(c_on)            # a relaxation
        _, f_on, _ = T.unpack(S.tm, off, jnp.asarray(x_on))
        fn_on = np.einsum("pc,pc->p", np.asarray(f_on), np.repeat(np.asarray(a_off.kin.foot_rot)[:, :, 2], per_foot, 0))
        active = bool((fn_on > base.f_max - 1e-3).any())
        f_max_active.append(active)
        if not active:
            assert abs(c_off - c_on) <= 1e-6 * abs(c_on), (c_on, c_off)
        _, f_off, _ = T.unpack(S.tm, off, jnp.asarray(x_off))
        f_off = np.asarray(f_off)
        fn_off = np.einsum("pc,pc->p", f_off, np.repeat(np.asarray(a_off.kin.foot_rot)[:, :, 2], per_foot, 0))
        assert (fn_off > -1e-6).all()
        swing = np.repeat(1.0 - np.asarray(stance), per_foot) > 0
        if swing.any():
            assert np.abs(f_off[swing]).max() < 1e-6
    assert not all(f_max_active)     # the equal-cost branch ran
    with pytest.raises(UsageError, match="normal_rows=False needs f_min=0"):
        T.TSIDConfig(f_min=5.0)
    assert T.TSIDConfig(normal_rows=True, f_min=5.0).f_min == 5.0


def test_soft_contact_mode(setup):
    """contact_mode='soft' (stance-foot rows as a w_contact-weighted cost): on feasible states it
    matches the hard QP (torques within 0.05 Nm, stance feet accelerating < 0.01 m/s^2 / rad/s^2);
    with the torque limits cut to 5 % the hard QP is primal infeasible (OSQP) but the soft one
    still solves, which is why the option exists (see TSIDConfig.contact_mode)."""
    import dataclasses

    S = setup
    soft = dataclasses.replace(CFG, contact_mode="soft")
    assert S.tm.rows(soft) == S.tm.rows(CFG) - 12

    def build_soft(dx, refs, stance):
        return S.builder(soft)(S.prep(dx), refs, stance)

    nu = S.m.nu
    for seed, stance in ((1, (1.0, 1.0)), (2, (1.0, 0.0))):
        d, refs = S.random_state(seed)
        qh, auxh, _ = S.build(mjx.put_data(S.m, d), refs, jnp.array(stance))
        qs, auxs = build_soft(mjx.put_data(S.m, d), refs, jnp.array(stance))
        assert qs.A.shape == (S.tm.rows(soft), S.tm.n_vars(soft))
        xh, xs = _osqp(qh), _osqp(qs)
        th = np.asarray(T.torques(auxh, jnp.asarray(xh, jnp.float32)))
        ts = np.asarray(T.torques(auxs, jnp.asarray(xs, jnp.float32)))
        assert np.abs(ts - th).max() < 0.05
        _, _, Jf, dJf, _ = _c_jacobians(S.m, d, S.info)
        for k in range(2):
            if stance[k]:
                assert np.abs(Jf[k] @ xs[:S.m.nv] + dJf[k]).max() < 1e-2
    # torque limits at 5 % and joint velocities x10 (large Jdot qd), double support: the torque
    # rows are the last nu rows of both QPs
    def cut(qp):
        P, q, A, l, u = (np.asarray(a, np.float64).copy() for a in qp)
        mid, half = (l[-nu:] + u[-nu:]) / 2, (u[-nu:] - l[-nu:]) / 2
        l[-nu:], u[-nu:] = mid - 0.05 * half, mid + 0.05 * half
        s = osqp.OSQP()
        s.setup(sp.csc_matrix(np.triu(P)), q, sp.csc_matrix(A), l, u, eps_abs=1e-7, eps_rel=1e-7,
                max_iter=100000, verbose=False)
        return s.solve().info.status

    if S.info.closed_chain:
        return   # its random state stays feasible at 5 % (the rods move less); the open chain shows the case
    d, refs = S.random_state(1)
    d.qvel[:] *= 10.0
    qh, _, _ = S.build(mjx.put_data(S.m, d), refs, jnp.ones(2))
    qs, _ = build_soft(mjx.put_data(S.m, d), refs, jnp.ones(2))
    assert cut(qh).startswith("primal infeasible")
    assert cut(qs) == "solved"


@pytest.mark.parametrize("mode,single", [("hard", False), ("soft", False), ("soft", True), ("hard", True)])
def test_eq_rows_are_the_leading_full_rank_equalities(setup, mode, single):
    """TSIDModel.eq_rows (the most QPSettings.eq_rows may keep exactly): in build_qp's QPs those
    leading rows have l = u and full row rank, at double and single support and in flight, and
    they are all the leading equalities that always have full rank (both feet's hard stance rows
    are zero on a swing foot)."""
    import dataclasses

    S = setup
    cfg = dataclasses.replace(CFG, contact_mode=mode, single_stance=single)
    k = S.tm.eq_rows(cfg)
    ua, nl = len(S.info.unactuated_dofs), S.tm.n_lambda
    assert k == (ua if (mode == "hard" and not single) else ua + (6 if mode == "hard" else 0) + nl)
    d, refs = S.random_state(3)
    stances = [(1.0, 0.0), (0.0, 1.0)] if single else [(1.0, 1.0), (1.0, 0.0), (0.0, 0.0)]
    for stance in stances:
        qp, _ = S.builder(cfg)(S.prep(mjx.put_data(S.m, d)), refs, jnp.array(stance))
        A, l, u = (np.asarray(a, np.float64) for a in (qp.A, qp.l, qp.u))
        np.testing.assert_array_equal(l[:k], u[:k])
        assert np.linalg.matrix_rank(A[:k]) == k, stance
        if mode == "hard" and not single and stance != (1.0, 1.0):
            assert np.linalg.matrix_rank(A[:k + 12]) < k + 12      # a swing foot's zero rows
