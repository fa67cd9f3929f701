"""identify_ltv on exact data, and on the real simulator against MuJoCo's own derivatives."""

import mujoco
import numpy as np
import pytest

from d2c import identify_ltv, tasks
from d2c.train import identify_around, initial_controls


def test_recovers_random_ltv_system_exactly():
    rng = np.random.default_rng(0)
    N, T, nx, nu = 9, 7, 5, 3
    A = rng.standard_normal((T, nx, nx))
    B = rng.standard_normal((T, nx, nu))
    # Non-white, badly scaled regressors: the paper's X X' = sigma I shortcut would fail here.
    dX = rng.standard_normal((N, T, nx)) * np.array([1e-3, 1.0, 10.0, 1e-2, 1.0])
    dU = rng.standard_normal((N, T, nu)) * 1e-4 + 0.5 * dX[..., :nu]
    dXn = np.einsum("tij,ntj->nti", A, dX) + np.einsum("tij,ntj->nti", B, dU)
    Ah, Bh = identify_ltv(dX, dU, dXn)
    assert Ah.shape == (T, nx, nx) and Bh.shape == (T, nx, nu)
    np.testing.assert_allclose(Ah, A, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(Bh, B, rtol=1e-6, atol=1e-6)


def test_rejects_bad_data():
    z = np.zeros((3, 2, 2))
    with pytest.raises(ValueError, match="at least 3"):
        identify_ltv(np.ones((2, 2, 2)), np.ones((2, 2, 1)), np.ones((2, 2, 2)))
    with pytest.raises(ValueError, match="shapes disagree"):
        identify_ltv(z, np.zeros((3, 1, 1)), z)
    with pytest.raises(ValueError, match="never perturbed"):
        identify_ltv(z, np.zeros((3, 2, 1)), z)


def _control_step_jacobians(model, substeps, x, u):
    """A, B of one control step from MuJoCo's finite differences, chained over substeps."""
    d = mujoco.MjData(model)
    nv, nu = model.nv, model.nu
    d.qpos[:] = x[: model.nq]
    d.qvel[:] = x[model.nq :]
    d.ctrl[:] = u
    A = np.eye(2 * nv)
    B = np.zeros((2 * nv, nu))
    for _ in range(substeps):
        a = np.zeros((2 * nv, 2 * nv))
        b = np.zeros((2 * nv, nu))
        mujoco.mjd_transitionFD(model, d, 1e-7, True, a, b, None, None)
        A, B = a @ A, a @ B + b
        mujoco.mj_step(model, d)
    return A, B


@pytest.mark.parametrize("name", ["pendulum", "swimmer3", "swimmer6"])
def test_identified_system_matches_mujoco_finite_differences(name):
    task = tasks.load(name)
    rng = np.random.default_rng(3)
    u = initial_controls(task, rng)
    if task.init_noise == 0:
        u = task.clip(0.3 * task.control_high * rng.standard_normal(u.shape))
    with task.system(nthread=2) as system:
        nominal = system.rollout(task.x0, u)
        A, B = identify_around(task, system, nominal.full[0], u, rng, samples=None, sigma=1e-6)
    # MuJoCo's derivatives at a few points along the nominal.
    for t in np.linspace(0, task.horizon - 1, 5).astype(int):
        Aref, Bref = _control_step_jacobians(task.model, task.substeps, nominal.x[0, t], u[t])
        # t = 0 is at rest, where the swimmers' fluid drag is not smooth: still 1e-5.
        assert np.abs(A[t] - Aref).max() < 5e-5 * (1 + np.abs(Aref).max()), t
        assert np.abs(B[t] - Bref).max() < 2e-5 * np.abs(Bref).max(), t


def test_cartpole_rk4_matches_central_differences_of_mj_step():
    # mjd_transitionFD refuses RK4; compare with plain central differences of mj_step.
    task = tasks.load("cartpole")
    rng = np.random.default_rng(4)
    u = task.clip(4.0 * rng.standard_normal((task.horizon, task.nu)))
    m = task.model
    with task.system(nthread=2) as system:
        nominal = system.rollout(task.x0, u)
        A, B = identify_around(task, system, nominal.full[0], u, rng, samples=None, sigma=1e-4)
    d = mujoco.MjData(m)

    def step(x, ut):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.ctrl[:] = x[: m.nq], x[m.nq :], ut
        for _ in range(task.substeps):
            mujoco.mj_step(m, d)
        return np.concatenate([d.qpos, d.qvel])

    h = 1e-6
    for t in (0, 10, 29):
        x, ut = nominal.x[0, t], u[t]
        Aref = np.stack([(step(x + h * e, ut) - step(x - h * e, ut)) / (2 * h) for e in np.eye(4)], axis=1)
        Bref = ((step(x, ut + h) - step(x, ut - h)) / (2 * h))[:, None]
        np.testing.assert_allclose(A[t], Aref, atol=1e-5 * (1 + np.abs(Aref).max()))
        np.testing.assert_allclose(B[t], Bref, atol=1e-5 * (1 + np.abs(Bref).max()))


LIMITS_AND_CONTACTS = """
<mujoco><worldbody>
  <geom type="plane" size="1 1 0.1"/>
  <body pos="0 0 0.5"><joint name="slide" type="slide" axis="0 0 1" range="-0.4 0.4"/><geom size="0.1"/></body>
</worldbody><actuator><motor joint="slide" ctrlrange="-1 1"/></actuator></mujoco>
"""


def _plans_both_ways(system, task, full, u, option, finish=False):
    """The forward-difference plan around the nominal (full, u) with ``option`` (a keyword of
    plan_perturbations) False and True, rolled out: ([identified (A, B), or the data with ``finish``], [rollouts])."""
    from d2c.identify import plan_perturbations

    half = 0.5 * (task.control_high - task.control_low)
    out, sizes = [], []
    for value in (False, True):
        plan = plan_perturbations(system, full, u, rng=np.random.default_rng(5), sigma_x=1e-7, sigma_u=1e-7 * half,
                                  control_low=task.control_low, control_high=task.control_high, central=False,
                                  **{option: value})
        ends = system.step(plan.starts, plan.controls)
        out.append(plan.finish(system, ends) if finish else plan.identify(system, ends))
        sizes.append(plan.rollouts)
    return out, sizes


@pytest.mark.parametrize("name", tasks.names())
def test_a_model_that_restarts_exactly_reproduces_its_recorded_nominal(name):
    # The assumption behind reuse_nominal, on every registered task that claims it: one control step
    # restarted from a recorded full state ends where the continuous simulation did, bit for bit.
    task = tasks.load(name)
    with task.system(1) as system:
        if not system.restarts_exactly:
            pytest.skip("constraints may be active: every baseline step is rolled out")
        u = initial_controls(task, np.random.default_rng(1))
        u = u + 0.3 * (task.control_high - task.control_low) * np.random.default_rng(2).standard_normal(u.shape)
        full = system.rollout_full(system.full_state(task.x0), task.clip(u)).full[0]
        np.testing.assert_array_equal(system.step(full[:-1], task.clip(u)), system.state_of(full[1:]))


def test_restarts_exactly_is_conservative():
    model = mujoco.MjModel.from_xml_string(LIMITS_AND_CONTACTS)
    from d2c.system import MujocoSystem
    assert not MujocoSystem(model).restarts_exactly  # a joint limit and a contact can be active
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    assert MujocoSystem(model).restarts_exactly  # no warmstart: nothing a restart could miss
    model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    assert MujocoSystem(model).restarts_exactly
    model.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)
    assert not MujocoSystem(model).restarts_exactly  # sleeping trees: more state a restart would miss
    assert tasks.load("pendulum").system(1).restarts_exactly
    assert not tasks.load("cartpole").system(1).restarts_exactly  # its rail limit


def test_a_model_whose_geoms_cannot_collide_restarts_exactly():
    # Contacts on, but no pair of geoms that MuJoCo would test (the shipped free-floating box, alone in its
    # world): no constraint can arise, so a restarted step ends bit for bit where the recording did, and the
    # identification reuses the nominal's end states (one rollout per step fewer, the same data).
    from conftest import EXAMPLES

    from d2c import taskfile

    task = taskfile.load_task(str(EXAMPLES / "free_body.toml"))
    assert not int(task.model.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    with task.system(1) as system:
        assert system.restarts_exactly
        u = task.clip(0.5 * task.control_high * np.random.default_rng(2).standard_normal((task.horizon, task.nu)))
        full = system.rollout_full(system.full_state(task.x0), u).full[0]
        np.testing.assert_array_equal(system.step(full[:-1], u), system.state_of(full[1:]))
        data, sizes = _plans_both_ways(system, task, full, u, "reuse_nominal", finish=True)
    for a, b in zip(*data):
        np.testing.assert_array_equal(a, b)
    at_limit = int(np.any((u >= task.control_high) | (u <= task.control_low), axis=1).sum())
    assert sizes[0] - sizes[1] == task.horizon - at_limit


@pytest.mark.parametrize("name", ["pendulum", "acrobot"])
def test_reusing_the_nominal_gives_the_same_data_with_fewer_rollouts(name):
    from d2c.identify import plan_perturbations

    task = tasks.load(name)
    with task.system(1) as system:
        u = task.clip(0.6 * task.control_high * np.sin(np.arange(task.horizon))[:, None] * np.ones(task.nu))
        u[::4] = task.control_high  # at the limit: the centre moves inside, so those steps are rolled out
        full = system.rollout_full(system.full_state(task.x0), u).full[0]
        half = 0.5 * (task.control_high - task.control_low)
        data, sizes = [], []
        for reuse in (False, True):
            plan = plan_perturbations(system, full, u, rng=np.random.default_rng(5), sigma_x=1e-7, sigma_u=1e-7 * half,
                                      control_low=task.control_low, control_high=task.control_high, central=False,
                                      reuse_nominal=reuse)
            data.append(plan.finish(system, system.step(plan.starts, plan.controls)))
            sizes.append(plan.rollouts)
        for a, b in zip(*data):
            np.testing.assert_array_equal(a, b)
        at_limit = int(np.any(u >= task.control_high, axis=1).sum())
        n = system.nx + task.nu
        assert sizes == [(n + 1) * task.horizon, n * task.horizon + at_limit]


def test_known_columns_of_ignorable_coordinates_are_not_fitted():
    # Pure math: coordinates 0 and 3 of the state never enter the dynamics (A_t e_j = e_j), so data that
    # never perturb them, with nx + nu - 2 samples, still determine A_t, B_t exactly.
    rng = np.random.default_rng(4)
    N, T, nx, nu = 7, 6, 5, 2
    known = (0, 3)
    A = rng.standard_normal((T, nx, nx))
    A[:, :, known] = np.eye(nx)[:, known]
    B = rng.standard_normal((T, nx, nu))
    dX = rng.standard_normal((N, T, nx))
    dX[..., known] = 0.0
    dU = rng.standard_normal((N, T, nu))
    dXn = np.einsum("tij,ntj->nti", A, dX) + np.einsum("tij,ntj->nti", B, dU)
    Ah, Bh = identify_ltv(dX, dU, dXn, ignorable=known)
    np.testing.assert_allclose(Ah, A, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(Bh, B, rtol=1e-9, atol=1e-9)
    assert np.array_equal(Ah[:, :, known], np.broadcast_to(np.eye(nx)[:, known], (T, nx, 2)))
    with pytest.raises(ValueError, match="never perturbed"):
        identify_ltv(dX, dU, dXn)  # without the structure the unperturbed coordinates are unknowns
    Ah, Bh = identify_ltv(dX[:5], dU[:5], dXn[:5], ignorable=known)  # nx + nu - 2 samples suffice
    np.testing.assert_allclose(Ah, A, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="at least 5"):
        identify_ltv(dX[:4], dU[:4], dXn[:4], ignorable=known)
    with pytest.raises(ValueError, match="not all in 0..4"):
        identify_ltv(dX, dU, dXn, ignorable=(5,))


def test_a_known_direction_gives_its_column_from_the_others():
    # Pure math: A_t W_t = Y_t is known with W_t = e_2 + (entries on coordinates 3 and 4), so data that never
    # perturb coordinate 2 (nor the ignorable 0) determine A_t, B_t exactly with nx + nu - 2 samples.
    rng = np.random.default_rng(8)
    N, T, nx, nu = 5, 6, 5, 2
    A = rng.standard_normal((T, nx, nx))
    A[:, :, 0] = np.eye(nx)[:, 0]
    B = rng.standard_normal((T, nx, nu))
    W = np.zeros((T, nx))
    W[:, 2] = 1.0
    W[:, 3:] = rng.standard_normal((T, 2))
    Y = np.einsum("tij,tj->ti", A, W)
    dX = rng.standard_normal((N, T, nx))
    dX[..., [0, 2]] = 0.0
    dU = rng.standard_normal((N, T, nu))
    dXn = np.einsum("tij,ntj->nti", A, dX) + np.einsum("tij,ntj->nti", B, dU)
    Ah, Bh = identify_ltv(dX, dU, dXn, ignorable=(0,), known_directions=(2, W, Y))
    np.testing.assert_allclose(Ah, A, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(Bh, B, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="at least 6"):
        identify_ltv(dX, dU, dXn, ignorable=(0,))  # without the direction, column 2 is one more unknown
    bad = dX.copy()
    bad[0, 0, 2] = 1e-3
    with pytest.raises(ValueError, match=r"perturb coordinates \[2\]"):
        identify_ltv(bad, dU, dXn, ignorable=(0,), known_directions=(2, W, Y))
    with pytest.raises(ValueError, match=r"W\[:, \[2\]\] the identity"):
        identify_ltv(dX, dU, dXn, ignorable=(0,), known_directions=(2, 2 * W, Y))
    with pytest.raises(ValueError, match="not ignorable"):
        identify_ltv(dX, dU, dXn, ignorable=(0,), known_directions=(0, W, Y))


def test_several_known_directions_give_their_columns_from_the_others():
    # Pure math: A_t W_t = Y_t known for three directions whose rows 2..4 are the identity and whose other
    # entries lie on coordinates 5 and 6 (as a free base's three turns), the ignorable 0 too: data that
    # never perturb 0, 2, 3, 4 determine A_t, B_t exactly with nx + nu - 4 samples.
    rng = np.random.default_rng(9)
    T, nx, nu = 6, 7, 2
    A = rng.standard_normal((T, nx, nx))
    A[:, :, 0] = np.eye(nx)[:, 0]
    B = rng.standard_normal((T, nx, nu))
    J = (2, 3, 4)
    W = np.zeros((T, nx, 3))
    W[:, J, :] = np.eye(3)
    W[:, 5:, :] = rng.standard_normal((T, 2, 3))
    Y = A @ W
    N = nx + nu - 4
    dX = rng.standard_normal((N, T, nx))
    dX[..., [0, *J]] = 0.0
    dU = rng.standard_normal((N, T, nu))
    dXn = np.einsum("tij,ntj->nti", A, dX) + np.einsum("tij,ntj->nti", B, dU)
    Ah, Bh = identify_ltv(dX, dU, dXn, ignorable=(0,), known_directions=(J, W, Y))
    np.testing.assert_allclose(Ah, A, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(Bh, B, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="the identity"):
        identify_ltv(dX, dU, dXn, ignorable=(0,), known_directions=(J, W[:, :, ::-1], Y))
    with pytest.raises(ValueError, match="distinct"):
        identify_ltv(dX, dU, dXn, ignorable=(0,), known_directions=((2, 2, 4), W, Y))
    with pytest.raises(ValueError, match="shape"):
        identify_ltv(dX, dU, dXn, ignorable=(0,), known_directions=(J, W[:, :, :2], Y[:, :, :2]))


PLANAR = """
<mujoco><option timestep="0.005" density="1000" {option}><flag contact="disable"/></option><worldbody>
  <body name="base" pos="0.3 -0.2 0.5" {quat}>
    <joint name="s1" type="slide" axis="{a1}" {slide}/><joint name="s2" type="slide" axis="{a2}"/>
    <joint name="turn" type="hinge" axis="{n}" pos="0.05 0.1 0" {hinge}/>
    <geom type="box" size="0.2 0.06 0.03" mass="1"/>
    <body pos="0.2 0 0"><joint name="a" axis="{n}" range="-1 1"/><geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.03"/>
      <body pos="0.25 0 0"><joint name="b" axis="{n}"/><geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.02"/></body>
    </body>
  </body>
</worldbody><actuator><motor joint="a" ctrlrange="-1 1"/><motor joint="b" ctrlrange="-1 1"/>{actuator}</actuator></mujoco>"""


def _planar(option="", quat="", a1="1 1 0", a2="-1 1 0", n="0 0 1", slide="", hinge="", actuator=""):
    from d2c.system import MujocoSystem

    return MujocoSystem(mujoco.MjModel.from_xml_string(PLANAR.format(
        option=option, quat=quat, a1=a1, a2=a2, n=n, slide=slide, hinge=hinge, actuator=actuator)), 1)


def test_a_planar_bases_rotation_is_found_only_where_it_is_a_symmetry():
    assert _planar().planar_rotation is not None  # slides along the diagonals, hinge off the body's origin
    rot = _planar(a1="-1 1 0", a2="1 1 0").planar_rotation  # the other handedness: the generator's sign
    np.testing.assert_allclose(rot.generator, [[0, 1], [-1, 0]], atol=1e-12)
    # turned in a plane that contains gravity: a symmetry only without gravity
    vertical = dict(a1="1 0 0", a2="0 0 1", n="0 1 0")
    assert _planar(**vertical).planar_rotation is None
    assert _planar(option='gravity="0 0 0"', **vertical).planar_rotation is not None
    assert _planar(quat='euler="90 0 0"', option='gravity="0 0 0"').planar_rotation is not None
    assert _planar(option='wind="0.5 0 0"').planar_rotation is None  # a wind in the plane
    assert _planar(option='wind="0 0 0.5"').planar_rotation is not None  # along the axis
    assert _planar(slide='damping="0.1"').planar_rotation is None  # anisotropic base
    assert _planar(hinge='range="-1 1"').planar_rotation is None
    assert _planar(hinge='stiffness="1"').planar_rotation is None
    assert _planar(actuator='<motor joint="s1" ctrlrange="-1 1"/>').planar_rotation is None  # a world-axis force
    assert _planar(actuator='<motor joint="turn" ctrlrange="-1 1"/>').planar_rotation is not None  # a torque turns
    assert _planar(a2="0 1 0").planar_rotation is None  # slides not orthogonal
    assert _planar(n="0 1 1").planar_rotation is None  # hinge not normal to them
    for name in ("pendulum", "cartpole", "acrobot", "fish"):
        assert tasks.load(name).system(1).planar_rotation is None, name
    assert tasks.load("swimmer3").system(1).rotation_symmetry.coordinates == (2,)


def test_a_planar_bases_rotation_gives_the_hinges_column():
    # The structured fit (the hinge unperturbed, its column from the turn) against MuJoCo's own derivatives,
    # on a random nominal of the planar arm above and with the other handedness.
    from d2c.identify import plan_perturbations

    for kw in ({}, dict(a1="-1 1 0", a2="1 1 0")):
        system = _planar(**kw)
        model, T, box = system.model, 40, np.ones(2)
        assert system.ignorable_coordinates == (0, 1) and system.planar_rotation.hinge == 2
        u = 0.8 * np.tanh(np.random.default_rng(3).standard_normal((T, 2)))
        x0 = np.concatenate([[0.1, -0.2, 0.7, 0.3, -0.4], [0.3, -0.5, 1.1, 0.2, -0.3]])
        full = system.rollout_full(system.full_state(x0[None]), u).full[0]
        x = system.state_of(full)
        plan = plan_perturbations(system, full, u, rng=np.random.default_rng(5), sigma_x=1e-7, sigma_u=1e-7,
                                  control_low=-box, control_high=box, central=False, structure=True)
        assert not np.any(plan.dX[..., :3])  # neither the slides nor the hinge are perturbed
        A, B = plan.identify(system, system.step(plan.starts, plan.controls))
        for t in (0, 13, 27, 39):
            Aref, Bref = _control_step_jacobians(model, 1, x[t], u[t])
            assert np.abs(A[t, :, 2] - Aref[:, 2]).max() < 5e-6 * (1 + np.abs(Aref).max()), t
            assert np.abs(A[t] - Aref).max() < 5e-6 * (1 + np.abs(Aref).max()), t
            assert np.abs(B[t] - Bref).max() < 2e-5 * np.abs(Bref).max(), t


FLOATING = """
<mujoco><option {option}/><worldbody>
  <geom name="floor" type="plane" size="5 5 0.1"/>
  <body name="base">{joints}<geom size="0.1 0.3" type="capsule"/>
    <body pos="0 0 0.3"><joint name="elbow" axis="0 1 0" {elbow}/><geom size="0.05 0.2" type="capsule"/></body>
  </body>
</worldbody><actuator><motor joint="elbow" ctrlrange="-1 1"/></actuator></mujoco>
"""
SLIDES = '<joint name="x" type="slide" axis="1 0 0"/><joint name="z" type="slide" axis="0 0 1"/>'


def test_ignorable_coordinates_are_found_only_where_nothing_can_see_the_position():
    from d2c.system import MujocoSystem

    def found(option="", joints=SLIDES, elbow=""):
        return MujocoSystem(mujoco.MjModel.from_xml_string(FLOATING.format(option=option, joints=joints,
                                                                              elbow=elbow))).ignorable_coordinates

    off = 'timestep="0.01"><flag contact="disable"/></option><option'
    assert found(off) == (0, 1)  # a floating base in a uniform world: both slides
    assert found(off, elbow='range="-1 1"') == (0, 1)  # a limit on another joint changes nothing
    assert found() == ()  # the floor can touch it
    assert found(off, joints='<joint type="hinge" axis="0 1 0"/>' + SLIDES) == ()  # slides in a turning frame
    assert found(off, joints='<joint type="slide" axis="1 0 0" range="-1 1"/>') == ()  # its own limit
    assert found(off, joints='<joint type="slide" axis="1 0 0" stiffness="1"/>') == ()  # a spring to a position
    assert found(off, joints='<freejoint/>') == (0, 1, 2)  # a free joint's translation
    # contacts on, but nothing it could touch: no floor to collide with is the same as no contacts
    assert MujocoSystem(mujoco.MjModel.from_xml_string(FLOATING.format(option="", joints=SLIDES, elbow="").replace(
        '<geom name="floor" type="plane" size="5 5 0.1"/>', ''))).ignorable_coordinates == (0, 1)
    # a motor on the slide: its force does not depend on where the body is; a position servo's does
    motor = FLOATING.format(option=off, joints=SLIDES, elbow="").replace(
        "</actuator>", '<motor joint="x" ctrlrange="-1 1"/></actuator>')
    assert MujocoSystem(mujoco.MjModel.from_xml_string(motor)).ignorable_coordinates == (0, 1)
    servo = motor.replace('<motor joint="x" ctrlrange="-1 1"/>', '<position joint="x" kp="10" ctrlrange="-1 1"/>')
    assert MujocoSystem(mujoco.MjModel.from_xml_string(servo)).ignorable_coordinates == (1,)
    # the constraint solver off: a floor it could touch exerts no force
    assert found('timestep="0.01"><flag constraint="disable"/></option><option') == (0, 1)
    assert tasks.load("swimmer3").system(1).ignorable_coordinates == (0, 1)
    assert tasks.load("fish").system(1).ignorable_coordinates == (0, 1, 2)  # its model has no constraints at all
    for name in ("pendulum", "cartpole", "acrobot"):  # fixed bases, the cart's rail
        assert tasks.load(name).system(1).ignorable_coordinates == (), name


@pytest.mark.parametrize("name", ["swimmer3", "swimmer6"])
def test_structured_identification_matches_the_generic_one_with_fewer_rollouts(name):
    # The swimmers: the root's translation is ignorable, and a step whose joints are all inside their
    # limits restarts exactly (recorded end state reused); both checked against the generic plan.
    task = tasks.load(name)
    with task.system(2) as system:
        # strong but inside the box (a control at its limit is rolled out anyway, see above)
        u = 0.9 * task.control_high * np.tanh(np.random.default_rng(6).standard_normal((task.horizon, task.nu)))
        full = system.rollout_full(system.full_state(task.x0), u).full[0]
        exact = system.restarts_exactly_at(system.state_of(full[:-1]))
        assert 0 < exact.sum() < task.horizon  # the random controls push some joints onto their limits
        np.testing.assert_array_equal(system.step(full[:-1][exact], u[exact]), system.state_of(full[1:][exact]))
        # iLQR's nominals come from the compiled closed loop (its line search): the same there
        out, applied = system.closed_loop(full[0], u[None], None, system.state_of(full[:-1]), task.control_low,
                                          task.control_high)
        cl, ok = out.full[0], system.restarts_exactly_at(out.x[0, :-1])
        np.testing.assert_array_equal(system.step(cl[:-1][ok], applied[0][ok]), out.x[0, 1:][ok])
        fits, sizes = _plans_both_ways(system, task, full, u, "structure")
    (A0, B0), (A1, B1) = fits
    e = np.eye(system.nx)[:, :2]
    assert np.array_equal(A1[:, :, :2], np.broadcast_to(e, A1[:, :, :2].shape))
    assert system.planar_rotation is not None and system.planar_rotation.hinge == 2  # the root's turn
    # Both as close to MuJoCo's own derivatives as the identification test above asks.
    x = system.state_of(full)
    for t in np.linspace(0, task.horizon - 1, 7).astype(int):
        Aref, Bref = _control_step_jacobians(task.model, task.substeps, x[t], u[t])
        for A, B in fits:
            assert np.abs(A[t] - Aref).max() < 5e-5 * (1 + np.abs(Aref).max()), t
            assert np.abs(B[t] - Bref).max() < 2e-5 * np.abs(Bref).max(), t
    n = system.nx + task.nu
    assert sizes == [(n + 1) * task.horizon, (n - 3) * task.horizon + int((~exact).sum())]


FREE_FLYER = """
<mujoco><option timestep="0.01" gravity="{gravity}" density="1000" {option}><flag contact="disable"/></option><worldbody>
  <body name="base" pos="0 0 1"><joint name="root" type="free" {root}/><geom type="box" size="0.1 0.05 0.03" mass="1"/>
    <body pos="0.1 0 0"><joint name="a" axis="0 0 1" range="-1 1"/><geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.02"/>
      <body pos="0.2 0 0"><joint name="b" axis="0 1 0"/><geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.02"/></body>
    </body>
  </body>
{bodies}</worldbody><actuator><motor joint="a" ctrlrange="-1 1"/><motor joint="b" ctrlrange="-1 1"/>{actuator}</actuator>
</mujoco>"""


def _free_flyer(gravity="0 0 -1", option="", root="", bodies="", actuator=""):
    return FREE_FLYER.format(gravity=gravity, option=option, root=root, bodies=bodies, actuator=actuator)


@pytest.mark.parametrize("gravity", ["0 0 -1", "0 0 0"])
def test_a_free_base_is_identified_as_exactly_as_the_rest_with_fewer_directions(gravity):
    # A model no built-in resembles: a two-link arm on a free-floating base (quaternion state) in a fluid,
    # contacts off, turned and moving at the start. Its three translations are found ignorable; without
    # gravity its three turns are symmetries too. The structured fit is as close to MuJoCo's own derivatives
    # as the generic one, with 3 (under gravity) or 6 (without) of 18 directions fewer per step.
    from d2c.identify import plan_perturbations
    from d2c.system import MujocoSystem

    model = mujoco.MjModel.from_xml_string(_free_flyer(gravity))
    system = MujocoSystem(model, 1)
    assert system.ignorable_coordinates == (0, 1, 2)
    assert (system.rotation_symmetry is None) == (gravity != "0 0 0")
    T, box = 50, np.ones(2)
    u = 0.8 * np.tanh(np.random.default_rng(0).standard_normal((T, 2)))
    qpos = model.qpos0.copy()
    qpos[3:7] = np.array([0.8, 0.3, -0.4, 0.2]) / np.linalg.norm([0.8, 0.3, -0.4, 0.2])
    qvel = 0.5 * np.random.default_rng(1).standard_normal(model.nv)
    full = system.rollout_full(system.full_state(np.concatenate([qpos, qvel])[None]), u).full[0]
    x = system.state_of(full)
    unperturbed = 3 if gravity != "0 0 0" else 6
    for structure in (False, True):
        plan = plan_perturbations(system, full, u, rng=np.random.default_rng(5), sigma_x=1e-7, sigma_u=1e-7,
                                  control_low=-box, control_high=box, central=False, structure=structure)
        A, B = plan.identify(system, system.step(plan.starts, plan.controls))
        assert plan.rollouts <= (19 if not structure else 19 - unperturbed) * T
        if structure:
            assert not np.any(plan.dX[..., :unperturbed])
        for t in (0, 10, 25, 49):
            Aref, Bref = _control_step_jacobians(model, 1, x[t], u[t])
            assert np.abs(A[t] - Aref).max() < 5e-6 * (1 + np.abs(Aref).max()), (structure, t)
            assert np.abs(A[t, :, 3:6] - Aref[:, 3:6]).max() < 5e-6 * (1 + np.abs(Aref).max()), (structure, t)
            assert np.abs(B[t] - Bref).max() < 2e-5 * np.abs(Bref).max(), (structure, t)


def test_a_free_bases_turns_are_found_only_in_empty_space():
    from d2c.system import MujocoSystem

    def rotation(**kw):
        return MujocoSystem(mujoco.MjModel.from_xml_string(_free_flyer(**kw)), 1).free_rotation

    assert rotation(gravity="0 0 0") is not None
    assert rotation(gravity="0 0 -1", option="><flag gravity=\"disable\"/></option><option") is not None
    assert rotation() is None  # gravity: only the turn about it is a symmetry
    assert rotation(gravity="0 0 0", option='wind="0.3 0 0"') is None
    assert rotation(gravity="0 0 0", root='damping="0.1"') is not None  # the same on all three translations
    assert rotation(gravity="0 0 0", root='armature="0.1"') is not None
    # a motor on the free joint pushes along a world axis, which does not turn with the base
    assert rotation(gravity="0 0 0", actuator='<motor joint="root" gear="1 0 0 0 0 0" ctrlrange="-1 1"/>') is None
    # a second free body: a joint outside the base's subtree, which the turn about the base would move
    other = '<body pos="2 0 0"><freejoint/><geom type="sphere" size="0.1"/></body>'
    assert rotation(gravity="0 0 0", bodies=other) is None
    assert tasks.load("fish").system(1).free_rotation.coordinates == (3, 4, 5)  # gravity disabled in its model
    for name in ("pendulum", "cartpole", "acrobot", "swimmer3", "swimmer6"):
        assert tasks.load(name).system(1).free_rotation is None, name


@pytest.mark.parametrize("name", ["fish", "eel"])
def test_a_free_swimmers_structured_identification_matches_mujocos_derivatives(name):
    # The fish (free base, gravity off, no constraints) and the example eel (free base, gravity and contacts
    # off, joint limits that become active): translations and turns unperturbed, 6 directions per step fewer,
    # as close to MuJoCo's own derivatives as the generic plan.
    from conftest import EXAMPLES

    from d2c import taskfile

    task = tasks.load("fish") if name == "fish" else taskfile.load_task(str(EXAMPLES / "eel.toml"))
    with task.system(2) as system:
        u = task.clip(0.5 * task.control_high * np.random.default_rng(6).standard_normal((task.horizon, task.nu)))
        full = system.rollout_full(system.full_state(task.x0), u).full[0]
        x = system.state_of(full)
        fits, sizes = _plans_both_ways(system, task, full, u, "structure")
    assert system.rotation_symmetry.coordinates == (3, 4, 5) and system.ignorable_coordinates == (0, 1, 2)
    assert sizes[0] - sizes[1] == 6 * task.horizon
    # steps clear of the joint limits over the whole control step (at an active limit both fits, like any
    # forward difference across the constraint solver, are off by 1e-4)
    model = task.model
    clear = np.ones(task.horizon, bool)
    for j in np.flatnonzero(model.jnt_limited):
        q = x[:, model.jnt_qposadr[j]]
        low, high = model.jnt_range[j] + np.array([0.05, -0.05])
        clear &= ((q > low) & (q < high))[:-1] & ((q > low) & (q < high))[1:]
    steps = np.flatnonzero(clear)
    assert steps.size > task.horizon // 2
    for t in steps[np.linspace(0, steps.size - 1, 4).astype(int)]:
        Aref, Bref = _control_step_jacobians(task.model, task.substeps, x[t], u[t])
        for A, B in fits:
            assert np.abs(A[t] - Aref).max() < 1e-5 * (1 + np.abs(Aref).max()), t
            assert np.abs(B[t] - Bref).max() < 1e-5 * np.abs(Bref).max(), t
