"""The Digit-like biped: mass, keyframes, names, hfield loading, and MJX vs MuJoCo C stepping."""
import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_loco import robot
from mjx_loco.common import UsageError

VARIANTS = [False, True]


@pytest.fixture(scope="module", params=VARIANTS, ids=["open", "closed"])
def model(request):
    m = robot.load_model(closed_chain=request.param)
    return m, robot.robot_info(m)


def test_mass_keyframes_and_feet(model):
    m, info = model
    assert abs(info.mass - 48.0) < 0.5
    d = mujoco.MjData(m)
    for key, height in ((robot.KEY_STAND, robot.STAND_HEIGHT), (robot.KEY_CROUCH, robot.CROUCH_HEIGHT)):
        mujoco.mj_resetDataKeyframe(m, d, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, key))
        mujoco.mj_forward(m, d)
        soles = d.site_xpos[np.array(info.contact_sites).reshape(-1)]
        np.testing.assert_allclose(soles[:, 2], 0.0, atol=1e-6)             # flat on the floor
        assert abs(d.xpos[info.pelvis_body][2] - height) < 1e-6
        for b in info.foot_bodies:
            np.testing.assert_allclose(d.xmat[b].reshape(3, 3)[:, 2], [0, 0, 1], atol=1e-6)
        if info.closed_chain:
            assert d.ne == 6 and np.abs(d.efc_pos[:d.ne]).max() < 1e-9     # loops closed
        # the CoM is over the support polygon (heel/toe sphere centres)
        com = d.subtree_com[info.pelvis_body]
        assert soles[:, 0].min() < com[0] < soles[:, 0].max() and abs(com[1]) < 1e-9
        np.testing.assert_allclose(robot.standing_qpos(info, height), d.qpos, atol=1e-6)
    # foot: 0.235 x 0.08 m, 4 spheres
    spheres = [g for g in range(m.ngeom) if m.geom_contype[g]]
    assert len(spheres) == 8 and set(m.geom_bodyid[spheres]) == set(info.foot_bodies)
    assert np.allclose(m.geom_size[spheres, 0], robot.SPHERE_RADIUS)


def test_names_limits_and_collision_filter(model):
    m, info = model
    assert m.nu == 12 and info.nv == (22 if info.closed_chain else 18)
    assert [m.actuator(i).name for i in range(m.nu)] == list(robot.ACTUATOR_NAMES)
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], info.torque_limits)
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 0], -np.array(info.torque_limits))
    assert m.actuator_ctrllimited.all()
    assert sorted(info.torque_limits)[-1] == 231.0 and min(info.torque_limits) == 42.0
    # only foot spheres (contype 1) collide, only with the ground (conaffinity 1): no self collision
    for g in range(m.ngeom):
        if m.geom_conaffinity[g]:
            assert m.geom_bodyid[g] == 0 and m.geom_contype[g] == 0
    assert m.opt.timestep == 0.001
    assert (m.dof_armature[6:] > 0).all()


def test_hfield_terrain():
    spec = robot.HFieldSpec(nrow=41, ncol=61, x0=-1.5, y0=-1.0, res=0.05, z_min=-1.0, z_range=2.0)
    h = np.full((41, 61), 0.1)
    h[:, 40:] = 0.3                                                 # a 20 cm step at x = 0.5
    m = robot.load_model(spec, heights=h)
    info = robot.robot_info(m)
    assert info.terrain_geom >= 0 and mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, robot.FLOOR_GEOM) < 0
    tg = info.terrain_geom
    z = m.hfield_data.reshape(41, 61) * m.hfield_size[0, 2] + m.geom_pos[tg, 2]
    np.testing.assert_allclose(z, h, atol=1e-5)                       # raw data, not renormalised
    np.testing.assert_allclose(m.geom_pos[tg, :2], [0.0, 0.0])        # grid centre
    d = mujoco.MjData(m)
    d.qpos[:] = robot.standing_qpos(info, robot.CROUCH_HEIGHT, ground_z=0.1 - 0.002)
    mujoco.mj_forward(m, d)
    assert d.ncon >= 8 and all(d.contact[i].geom[0] == tg or d.contact[i].geom[1] == tg for i in range(d.ncon))
    with pytest.raises(UsageError):
        robot.load_model(spec, heights=np.zeros((3, 3)))


def _in_contact_state(m, info, seed):
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    d.qpos[:] = info.key(robot.KEY_CROUCH)
    d.qpos[2] -= 0.003                                 # 3 mm into the floor: 8 active contacts
    d.ctrl[:] = rng.uniform(-0.3, 0.3, m.nu) * np.array(info.torque_limits)
    return d, rng


@pytest.mark.parametrize("closed", VARIANTS, ids=["open", "closed"])
def test_mjx_step_matches_mujoco_c(closed):
    """A few MJX steps from a state in contact equal mj_step (float32 tolerance).

    Open chain: from random velocities. Closed chain: MuJoCo C >= 4.0 adds -Jdot qd of the two
    anchors to the reference acceleration of `connect` rows, MJX 3.17 does not (checked exactly
    below), so the two agree when that term is small: start at rest.
    """
    m = robot.load_model(closed_chain=closed)
    info = robot.robot_info(m)
    d, rng = _in_contact_state(m, info, 0)
    if not closed:
        d.qvel[:] = rng.normal(size=m.nv) * 0.3
    mujoco.mj_forward(m, d)
    assert d.ncon == 8
    mx = mjx.put_model(m)
    dx = mjx.put_data(m, d)
    step = jax.jit(mjx.step)
    for _ in range(5):
        mujoco.mj_step(m, d)
        dx = step(mx, dx)
    np.testing.assert_allclose(np.asarray(dx.qpos), d.qpos, atol=2e-6)
    np.testing.assert_allclose(np.asarray(dx.qvel), d.qvel, atol=2e-3 if closed else 5e-5,
                               rtol=1e-3)
    if closed:
        # the known difference, exactly: aref_C - aref_MJX = -(Jdot_1 - Jdot_2) qd on the connect rows
        d.qvel[:] = rng.normal(size=m.nv) * 0.3
        mujoco.mj_forward(m, d)
        # the step's forward pass leaves efc_aref of the state it started from (the same compiled
        # step as above: a separate mjx.forward program costs ~20 s of CPU compile)
        dx = step(mx, mjx.put_data(m, d))
        diff = d.efc_aref[:d.ne] - np.asarray(dx._impl.efc_aref)[:d.ne]
        jdq = []
        for e in range(m.neq):
            b1, b2 = m.eq_obj1id[e], m.eq_obj2id[e]
            p1 = d.xpos[b1] + d.xmat[b1].reshape(3, 3) @ m.eq_data[e, 0:3]
            p2 = d.xpos[b2] + d.xmat[b2].reshape(3, 3) @ m.eq_data[e, 3:6]
            j1, j2 = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jacDot(m, d, j1, None, p1, b1)
            mujoco.mj_jacDot(m, d, j2, None, p2, b2)
            jdq.append((j1 - j2) @ d.qvel)
        np.testing.assert_allclose(diff, -np.concatenate(jdq), atol=2e-3 * max(1.0, np.abs(diff).max()))
