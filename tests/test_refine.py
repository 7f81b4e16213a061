"""The Gauss–Newton refiner of SAG-GCN v2: its cost is the loss, its gradient the cost's, its steps descend."""

import numpy as np
import pytest
import torch

from dextele.motion.synth import synthesize
from dextele.retarget.losses import SAG_WEIGHTS, RetargetLoss, make_targets
from dextele.retarget.refine import GaussNewtonRefiner, segment_closest
from dextele.robot import load_robot
from dextele.robot.kinematics import kinematics_of


@pytest.fixture(scope="module", params=["yumi", "rmc-da"])
def setup(request):
    robot = load_robot(request.param)
    kin = kinematics_of(robot)
    loss = RetargetLoss(kin)
    clip = synthesize(1.0, 30.0, seed=11, noise=0.0)
    return robot, kin, loss, clip, make_targets(clip, kin)


def _random_q(robot, rng, margin=0.05):
    lo, hi = robot.limits[:, 0], robot.limits[:, 1]
    return rng.uniform(lo + margin * (hi - lo), hi - margin * (hi - lo))


def test_cost_equals_the_paper_loss(setup):
    """With the paper's weights the refiner's data cost of a frame is the training loss of that frame (the
    loss averages over the two sides, the refiner sums them), the dynamics term included."""
    robot, kin, loss, clip, tg = setup
    ref = GaussNewtonRefiner(loss, kin, SAG_WEIGHTS, prior=0.0)
    rng = np.random.default_rng(0)
    q = np.stack([_random_q(robot, rng), _random_q(robot, rng)])
    # frame 1 after frame 0: the dynamics term against frame 0's robot arm and targets
    terms = loss.terms(torch.tensor(q, dtype=torch.float32), tg[4:6])
    terms1 = loss.terms(torch.tensor(q[1:], dtype=torch.float32), tg[5:6])
    params = ref.pack(tg[4:6])
    _, _, _, arm = ref.evaluate(q, params)
    p1 = params[:, 1].copy()
    p1[ref.prev_slice] = ref.prev_columns(arm[0], params[:, 0])
    _, _, cost, _ = ref.evaluate(q[1:], p1[:, None])
    expected = sum(SAG_WEIGHTS.get(k, 0.0) * float(v) for k, v in terms1.items() if k not in ("d", "col"))
    expected += SAG_WEIGHTS["d"] * float(terms["d"])  # one step, as the two-frame loss computes it
    expected = 2 * expected + SAG_WEIGHTS["col"] * float(terms1["col"])  # the loss does not average col
    assert cost[0] == pytest.approx(expected, rel=1e-4)


def test_gradient_matches_finite_differences(setup):
    """``2 Jᵀr`` is the gradient of the data cost (central differences), collisions included."""
    robot, kin, loss, clip, tg = setup
    weights = SAG_WEIGHTS | {"shoulder": 300.0, "elbow": 100.0, "elbow_pos": 1000.0}
    ref = GaussNewtonRefiner(loss, kin, weights, prior=0.0)
    params = ref.pack(tg[7:8])
    rng = np.random.default_rng(1)
    checked_collision = False
    for trial in range(40):
        q = _random_q(robot, rng)[None]
        _, g, cost, _ = ref.evaluate(q, params)
        colliding = ref._collision(q, *ref._outputs(q, params)[4:])[2][0] > 0
        if trial > 2 and not colliding:
            continue
        h = 1e-6
        fd = np.zeros(kin.n)
        for j in range(kin.n):
            e = np.zeros(kin.n)
            e[j] = h
            fd[j] = (ref.evaluate(q + e, params)[2][0] - ref.evaluate(q - e, params)[2][0]) / (2 * h)
        np.testing.assert_allclose(2 * g[0], fd, rtol=2e-3, atol=2e-3 * max(1.0, np.abs(fd).max()))
        checked_collision |= bool(colliding)
        if checked_collision and trial > 2:
            break
    if robot.name == "yumi":  # its hands reach the other arm often; rmc-da's arms rarely meet at random
        assert checked_collision, "no random pose with touching capsules to check the collision gradient"


def test_finger_terms_do_not_depend_on_the_arm_joints(setup):
    """The graph writes the finger terms in the wrist's joint frame: its normal equations have no arm-hand
    blocks (they are zero in value anyway; the collision hinge, added outside the graph, is the one term
    that couples them), while the hands' own blocks are there."""
    robot, kin, loss, clip, tg = setup
    ref = GaussNewtonRefiner(loss, kin, SAG_WEIGHTS, prior=0.0)
    rng = np.random.default_rng(3)
    q = np.stack([_random_q(robot, rng) for _ in range(3)])
    H = ref._outputs(q, np.repeat(ref.pack(tg[2:3]), 3, axis=1))[0]
    sl = robot.descriptor.joint_slices()
    for arm in ("left_arm", "right_arm"):
        for hand in ("left_hand", "right_hand"):
            assert not H[:, sl[arm], sl[hand]].any() and not H[:, sl[hand], sl[arm]].any()
    for hand in ("left_hand", "right_hand"):
        assert np.abs(H[:, sl[hand], sl[hand]]).max() > 1e-3


def test_capsule_end_point_jacobians_match_finite_differences(setup):
    """The collision hinge's Jacobians come from the capsule end points' (a second function of the graph):
    they are the end points' derivatives, column by column."""
    robot, kin, loss, clip, tg = setup
    ref = GaussNewtonRefiner(loss, kin, SAG_WEIGHTS, prior=0.0)
    q = _random_q(robot, np.random.default_rng(5))[None]
    params = ref.pack(tg[0:1])
    J, h = ref._cap_jacobians(q[0]), 1e-6
    assert np.abs(J).max() > 0.1
    for j in range(kin.n):
        e = np.zeros(kin.n)
        e[j] = h
        ends = [ref._outputs(q + sign * e, params)[4][0] for sign in (1.0, -1.0)]  # [C, 2, 3]
        np.testing.assert_allclose(J[..., j], (ends[0] - ends[1]) / (2 * h), atol=1e-6)


def test_elbow_position_term_is_the_weighted_squared_elbow_distance(setup):
    """``elbow_pos`` alone: the cost is ``w Σ_sides ‖p_elbow − p̂_elbow‖²`` with the elbow from Pinocchio's FK
    and the target the mapped human elbow (the point MPJPE scores)."""
    robot, kin, loss, clip, tg = setup
    w = 1000.0
    ref = GaussNewtonRefiner(loss, kin, {"elbow_pos": w}, prior=0.0)
    rng = np.random.default_rng(4)
    q = _random_q(robot, rng)
    _, _, cost, _ = ref.evaluate(q[None], ref.pack(tg[3:4]))
    elbows = [robot.descriptor.arms[s].frames.elbow for s in ("left", "right")]
    points, _ = kin.pin_fk(q, elbows)
    target = tg.arm[3, :, 1].double().numpy()  # [2 sides, 3]: the elbow targets
    expected = w * float(((np.asarray(points) - target) ** 2).sum())
    assert cost[0] == pytest.approx(expected, rel=1e-6)


def test_orientation_scale_weighs_each_arms_orientation_term(setup):
    """``scale_orientation(params, [a, b])``: the left hand's orientation term × a², the right's × b², the
    other terms unchanged (the residual is scaled); :meth:`pack` gives 1; the input is not modified."""
    robot, kin, loss, clip, tg = setup
    ref = GaussNewtonRefiner(loss, kin, SAG_WEIGHTS, prior=0.0)
    ori = GaussNewtonRefiner(loss, kin, {"ori": SAG_WEIGHTS["ori"]}, prior=0.0)
    q = _random_q(robot, np.random.default_rng(7))[None]
    p = ref.pack(tg[2:3])
    before = p.copy()
    one = ref.evaluate(q, p)[2][0]
    left_only, right_only = ori.evaluate(q, ori.arm_only(p, 0))[2][0], ori.evaluate(q, ori.arm_only(p, 1))[2][0]
    assert left_only > 0 and right_only > 0
    scaled = ref.evaluate(q, ref.scale_orientation(p, [0.5, 2.0]))[2][0]
    assert scaled == pytest.approx(one + (0.25 - 1) * left_only + (4 - 1) * right_only, rel=1e-9)
    np.testing.assert_array_equal(p, before)
    assert ref.evaluate(q, ref.scale_orientation(p, [1.0, 1.0]))[2][0] == one


def test_refine_descends_and_stays_within_limits(setup):
    robot, kin, loss, clip, tg = setup
    ref = GaussNewtonRefiner(loss, kin, SAG_WEIGHTS, prior=0.1)
    rng = np.random.default_rng(2)
    q0 = np.stack([_random_q(robot, rng, 0.0) for _ in range(6)])
    params = ref.pack(tg[:6])
    start = ref.state(q0, q0, params)["cost"]
    costs = [start]
    q = q0
    for iters in (1, 3, 10):
        q, cost = ref.refine(q0, params, iters)
        costs.append(cost)
        assert np.all(q >= robot.limits[:, 0] - 1e-12) and np.all(q <= robot.limits[:, 1] + 1e-12)
    costs = np.array(costs)
    assert np.all(np.diff(costs, axis=0) <= 1e-9 * costs[:-1])  # never worse with more steps
    assert np.all(costs[-1] < 0.75 * costs[0]) and costs[-1].sum() < 0.4 * costs[0].sum()  # a real descent


def test_a_prior_per_joint(setup):
    """``prior`` may be one weight per row and joint [B, N]: the cost adds ``Σ_j μ_j (q_j − q0_j)²`` (checked by
    hand), a constant one is the per-row one, and a joint with a much larger weight stays nearer its anchor."""
    robot, kin, loss, clip, tg = setup
    ref = GaussNewtonRefiner(loss, kin, SAG_WEIGHTS, prior=0.1)
    rng = np.random.default_rng(8)
    q0 = np.stack([_random_q(robot, rng) for _ in range(2)])
    q = np.stack([_random_q(robot, rng) for _ in range(2)])
    params = ref.pack(tg[:2])
    mu = rng.uniform(0.1, 2.0, q.shape)
    data = ref.evaluate(q, params)[2]
    np.testing.assert_allclose(ref.state(q, q0, params, mu)["cost"], data + (mu * (q - q0) ** 2).sum(1), rtol=1e-12)
    rows = np.array([0.3, 0.7])
    q_row, c_row = ref.refine(q0, params, 4, q_start=q, prior=rows)
    q_joint, c_joint = ref.refine(q0, params, 4, q_start=q, prior=np.repeat(rows[:, None], kin.n, 1))
    np.testing.assert_allclose(q_joint, q_row, atol=1e-12)
    np.testing.assert_allclose(c_joint, c_row, rtol=1e-12)
    heavy = np.full(q.shape, 0.01)
    heavy[:, 0] = 1e4
    q_heavy, _ = ref.refine(q0, params, 6, q_start=q, prior=heavy)
    q_light, _ = ref.refine(q0, params, 6, q_start=q, prior=np.full(q.shape, 0.01))
    assert np.all(np.abs(q_heavy[:, 0] - q0[:, 0]) < np.abs(q_light[:, 0] - q0[:, 0]))


def test_adaptive_steps_go_on_while_a_step_gains_more_than_tol(setup):
    """``max_iters``/``tol``: after ``iters`` steps the refinement goes on while the last step removed more
    than ``tol`` of some row's cost, and stops at the first step that did not (the same poses as that many
    fixed steps)."""
    robot, kin, loss, clip, tg = setup
    ref = GaussNewtonRefiner(loss, kin, SAG_WEIGHTS, prior=0.1)
    rng = np.random.default_rng(5)
    q0 = np.stack([_random_q(robot, rng, 0.0) for _ in range(3)])
    params = ref.pack(tg[:3])
    ref.refine(q0, params, 1, max_iters=8, tol=1.0)  # no step removes more than the whole cost
    assert ref.last_iters == 1
    q, cost = ref.refine(q0, params, 2, max_iters=20, tol=0.2)
    k = ref.last_iters
    assert 2 < k < 20  # from random poses: it went on, and stopped by the rule, not at the cap
    costs = [ref.state(q0, q0, params)["cost"]] + [ref.refine(q0, params, j)[1] for j in range(1, k + 1)]
    np.testing.assert_allclose(cost, costs[k])
    np.testing.assert_allclose(q, ref.refine(q0, params, k)[0])
    gain = lambda j: costs[j - 1] - costs[j]  # noqa: E731: what step j removed, per row
    for j in range(2, k):  # every step that led on gained more than tol somewhere
        assert np.any(gain(j) > 0.2 * costs[j - 1])
    assert np.all(gain(k) <= 0.2 * costs[k - 1])  # and the last one did not, in any row


def test_segment_closest_against_brute_force():
    rng = np.random.default_rng(3)
    p1, q1, p2, q2 = rng.normal(size=(4, 200, 3))
    c1, c2, d, s, t = segment_closest(p1, q1, p2, q2)
    grid = np.linspace(0, 1, 201)
    a = p1[:, None] + (q1 - p1)[:, None] * grid[None, :, None]  # [200, G, 3]
    b = p2[:, None] + (q2 - p2)[:, None] * grid[None, :, None]
    brute = np.linalg.norm(a[:, :, None] - b[:, None], axis=-1).min(axis=(1, 2))
    assert np.all(d <= brute + 1e-9) and np.all(d >= brute - 0.02)
    np.testing.assert_allclose(c1, p1 + (q1 - p1) * s[:, None])
    np.testing.assert_allclose(np.linalg.norm(c1 - c2, axis=-1), d, atol=1e-6)


def test_graph_penetrations_equal_numpy_segment_distances(setup):
    """The graph's per-pair penetration (CasADi) equals r_a + r_b + margin − d from :func:`segment_closest`
    on its capsule end points, and its closest points' parameters s, t that function's, over random poses,
    touching pairs and distant ones alike."""
    from dextele.retarget.losses import COLLISION_MARGIN
    from dextele.retarget.refine import segment_closest

    robot, kin, loss, clip, tg = setup
    ref = GaussNewtonRefiner(loss, kin, SAG_WEIGHTS)
    if not ref.has_collision:
        pytest.skip(f"{robot.name} has no collision capsules")
    rng = np.random.default_rng(3)
    q = np.stack([_random_q(robot, rng) for _ in range(5)])
    *_, ends, pen = ref._outputs(q, np.repeat(ref.pack(tg[7:8]), 5, axis=1))
    i, j = ref._pairs[:, 0], ref._pairs[:, 1]
    _, _, dist, s, t = segment_closest(ends[:, i, 0], ends[:, i, 1], ends[:, j, 0], ends[:, j, 1])
    pen, st = pen[:, :len(i)], pen[:, len(i):].reshape(5, len(i), 2)
    np.testing.assert_allclose(pen, ref._radius[i] + ref._radius[j] + COLLISION_MARGIN - dist, atol=1e-9)
    np.testing.assert_allclose(st, np.stack([s, t], axis=-1), atol=1e-9)
    assert (pen < 0).any()
