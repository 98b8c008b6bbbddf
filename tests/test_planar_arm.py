"""The arm of scenario B: pytorch-kinematics FK against the closed-form planar formula, reward derivatives
through it against closed form and finite differences, any serial chain (3 links), config errors."""

import math

import pytest
import torch

from torchgc.derivatives import jet
from torchgc.rollout import Evaluation, Trajectories
from torchgc.systems import build_problem, system_config
from torchgc.systems.planar_arm import kinematics, summarize

PI = math.pi
OBSTACLES = [(0.92, 1.31), (-0.41, 1.55)]
SCENARIO_B = dict(
    goal=[-1.6, 0.8],
    goal_weight=[[10.0, 0.0], [0.0, 10.0]],
    control_cost=[[2.0, 0.0], [0.0, 2.0]],
    obstacles=[dict(start=list(c), alpha=1000.0, covariance=[[0.09, 0.0], [0.0, 0.09]]) for c in OBSTACLES],
    joint_limits=dict(low=[0.0, 0.0], high=[PI, PI]),
    horizon=2.0,
    dt=0.01,
)


def planar_points(theta, s, lengths):
    """Closed-form planar chain: points at arc lengths s along links of ``lengths`` (joint i relative to
    link i-1), with their first and second derivatives in the angles.

    theta: (B, d), s: (z,) -> p (B, z, 2), J (B, z, 2, d), H (B, z, 2, d, d).
    """
    B, d = theta.shape
    phi = theta.cumsum(-1)  # absolute link angles
    ends = torch.tensor(lengths, dtype=theta.dtype).cumsum(0)
    starts = ends - torch.tensor(lengths, dtype=theta.dtype)
    # length of link i covered by arc length s: clamp(s - start_i, 0, l_i)
    cover = (s[:, None] - starts).clamp(min=0) - (s[:, None] - ends).clamp(min=0)  # (z, d)
    u = torch.stack([phi.cos(), phi.sin()], -1)  # (B, d, 2)
    du = torch.stack([-phi.sin(), phi.cos()], -1)
    p = torch.einsum("zi,bic->bzc", cover, u)
    # link i's absolute angle depends on joints j <= i: d phi_i / d theta_j = [j <= i]
    dep = torch.tril(torch.ones(d, d, dtype=theta.dtype))  # (i, j)
    J = torch.einsum("zi,bic,ij->bzcj", cover, du, dep)
    H = -torch.einsum("zi,bic,ij,ik->bzcjk", cover, u, dep, dep)
    return p, J, H


def arc_lengths(total, z):
    return (torch.arange(z, dtype=torch.float64) + 0.5) * total / z


def closed_form_rewards(theta, z=500):
    """Scenario B's g and g_T with gradients and Hessians by the chain rule on the closed-form FK."""
    p, J, H = planar_points(theta, arc_lengths(2.0, z), [1.0, 1.0])
    P = torch.eye(2, dtype=theta.dtype) / 0.09
    g, dg, d2g = 0.0, 0.0, 0.0
    for mu in OBSTACLES:
        e = p - torch.tensor(mu, dtype=theta.dtype)
        Pe = e @ P
        f = torch.exp(-(Pe * e).sum(-1))  # (B, z)
        grad_p = -2 * Pe * f[..., None]
        hess_p = (4 * Pe[..., :, None] * Pe[..., None, :] - 2 * P) * f[..., None, None]
        g = g - 1000.0 * f.mean(1)
        dg = dg - 1000.0 * torch.einsum("bzc,bzcj->bj", grad_p, J) / z
        d2g = (
            d2g
            - 1000.0
            * (torch.einsum("bzcj,bzce,bzek->bjk", J, hess_p, J) + torch.einsum("bzc,bzcjk->bjk", grad_p, H))
            / z
        )
    for edge in (-0.2, PI + 0.2):  # the joint limits as docs/scenarios.md B writes them
        y = theta - edge
        b = torch.exp(-((y / 0.15) ** 2))
        g = g - 50 * b.sum(-1)
        dg = dg - 50 * (-2 * y / 0.15**2 * b)
        d2g = d2g - 50 * torch.diag_embed((4 * y**2 / 0.15**4 - 2 / 0.15**2) * b)
    tip_p, tip_J, tip_H = (t[:, -1] for t in planar_points(theta, torch.tensor([2.0], dtype=theta.dtype), [1, 1]))
    Lam = 10 * torch.eye(2, dtype=theta.dtype)
    e = tip_p - torch.tensor([-1.6, 0.8], dtype=theta.dtype)
    Le = e @ Lam
    gT = -(Le * e).sum(-1)
    dgT = -2 * torch.einsum("bc,bcj->bj", Le, tip_J)
    d2gT = -2 * (torch.einsum("bcj,ce,bek->bjk", tip_J, Lam, tip_J) + torch.einsum("bc,bcjk->bjk", Le, tip_H))
    return (g, dg, d2g), (gT, dgT, d2gT)


@pytest.fixture(scope="module")
def arm_problem():
    return build_problem("planar_arm", SCENARIO_B)


def random_angles(n, d=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(n, d, generator=gen, dtype=torch.float64) * (PI + 0.6) - 0.3


def test_fk_matches_closed_form_planar_formula():
    arm = kinematics(system_config("planar_arm", SCENARIO_B))
    theta = random_angles(64)
    p, _, _ = planar_points(theta, arc_lengths(2.0, 500), [1.0, 1.0])
    torch.testing.assert_close(arm.world_points(theta), p, rtol=0, atol=1e-14)
    tip = torch.stack([theta[:, 0].cos() + theta.sum(-1).cos(), theta[:, 0].sin() + theta.sum(-1).sin()], -1)
    torch.testing.assert_close(arm.end_effector(theta), tip, rtol=0, atol=1e-14)


def test_reward_derivatives_through_fk_match_closed_form_and_finite_differences(arm_problem):
    theta = random_angles(40, seed=1)
    t = torch.zeros(40, dtype=torch.float64)
    g = jet(lambda x: arm_problem.state_reward(t, x), theta, 2)
    gT = jet(arm_problem.terminal_reward, theta, 2)
    for ours, exact in zip((g, gT), closed_form_rewards(theta)):
        for n, (a, b) in enumerate(zip(ours, exact)):
            scale = b.abs().max().clamp_min(1.0)
            assert (a - b).abs().max() / scale < 1e-12, f"order {n}: jet through pytorch-kinematics is off"
    # central differences of the value (gradient) and of the jet gradient (Hessian)
    h = 1e-6
    eye = torch.eye(2, dtype=torch.float64)
    for f, (_, grad, hess) in ((lambda x: arm_problem.state_reward(t, x), g), (arm_problem.terminal_reward, gT)):
        fd_grad = torch.stack([(f(theta + h * e) - f(theta - h * e)) / (2 * h) for e in eye], -1)
        fd_hess = torch.stack([(jet(f, theta + h * e, 1)[1] - jet(f, theta - h * e, 1)[1]) / (2 * h) for e in eye], -1)
        assert (fd_grad - grad).abs().max() / grad.abs().max() < 1e-7
        assert (fd_hess - hess).abs().max() / hess.abs().max() < 1e-7


def test_world_points_are_evenly_spaced_segment_centres():
    arm = kinematics(system_config("planar_arm", SCENARIO_B))
    straight = torch.zeros(1, 2, dtype=torch.float64)  # the arm along the x axis: psi_j = (s_j, 0)
    pts = arm.world_points(straight)[0]
    assert pts.shape == (500, 2)
    torch.testing.assert_close(pts[:, 0], arc_lengths(2.0, 500), rtol=0, atol=1e-15)
    assert pts[:, 1].abs().max() < 1e-15


def serial_urdf(name, joints):
    """A serial chain base -> l1 -> ... -> tip: joints are (xyz of the origin, axis or None for fixed)."""
    links = ["base"] + [f"l{i}" for i in range(1, len(joints))] + ["tip"]
    body = "".join(f'<link name="{link}"/>' for link in links) + "".join(
        f'<joint name="j{i}" type="{"fixed" if axis is None else "revolute"}"><parent link="{links[i]}"/>'
        f'<child link="{links[i + 1]}"/><origin xyz="{xyz}"/>'
        + ("" if axis is None else f'<axis xyz="{axis}"/><limit lower="-3" upper="3" effort="1" velocity="1"/>')
        + "</joint>"
        for i, (xyz, axis) in enumerate(joints)
    )
    return f'<?xml version="1.0"?><robot name="{name}">{body}</robot>'


THREE_LINK_URDF = serial_urdf(
    "three_link", [("0 0 0", "0 0 1"), ("0.5 0 0", "0 0 1"), ("0.75 0 0", "0 0 1"), ("0.25 0 0", None)]
)


def test_any_serial_chain_three_links(tmp_path):
    # link lengths exact in float32: pytorch-kinematics 0.10 parses URDF origins as float32 (see planar_arm.py)
    urdf = tmp_path / "three_link.urdf"
    urdf.write_text(THREE_LINK_URDF)
    cfg = dict(
        SCENARIO_B,
        urdf=str(urdf),
        end_link="tip",
        n_points=90,
        joint_limits=dict(low=[0.0] * 3, high=[PI] * 3),
        control_cost=torch.eye(3).tolist(),
    )
    problem = build_problem("planar_arm", cfg)
    assert problem.state_dim == 3 and problem.control_dim == 3
    theta = random_angles(16, d=3, seed=2)
    p, _, _ = planar_points(theta, arc_lengths(1.5, 90), [0.5, 0.75, 0.25])
    arm = kinematics(system_config("planar_arm", cfg))
    torch.testing.assert_close(arm.world_points(theta), p, rtol=0, atol=1e-14)
    # the goal reward's gradient by jet equals the chain rule on the closed-form tip Jacobian
    tip_s = torch.tensor([1.5], dtype=torch.float64)
    tip, tip_J, _ = (t[:, -1] for t in planar_points(theta, tip_s, [0.5, 0.75, 0.25]))
    e = tip - torch.tensor([-1.6, 0.8], dtype=torch.float64)
    grad = jet(problem.terminal_reward, theta, 1)[1]
    torch.testing.assert_close(grad, -20 * torch.einsum("bc,bcj->bj", e, tip_J), rtol=1e-12, atol=1e-12)
    problem.check(theta)


def test_follows_dtype():
    problem = build_problem("planar_arm", SCENARIO_B, dtype=torch.float32)
    theta = random_angles(5).float()
    problem.check(theta)  # every callable returns float32 on the input's device
    assert problem.state_reward(torch.zeros(5), theta).dtype == torch.float32


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (dict(end_link="hand"), "problem.end_link"),
        (dict(urdf="no_such_arm.urdf"), "planar_arm_2dof.urdf"),
        (dict(joint_limits=dict(low=[0.0], high=[PI])), "problem.joint_limits"),
        (dict(goal=[-1.6, 0.8, 0.0], goal_weight=torch.eye(3).tolist()), "problem.obstacles"),
    ],
)
def test_config_errors_say_what_to_fix(change, message):
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        build_problem("planar_arm", dict(SCENARIO_B, **change))


def test_config_typo_names_the_key():
    with pytest.raises(ValueError, match="problem.gaol"):
        build_problem("planar_arm", dict(SCENARIO_B, gaol=[0.0, 0.0]))


def test_summarize_counts_contact_along_trajectories(arm_problem):
    # tip on obstacle 1's centre (0.92, 1.31) at radius r: theta2 = acos((r^2 - 2) / 2), theta1 = atan2 - theta2 / 2
    theta2 = math.acos((0.92**2 + 1.31**2 - 2) / 2)
    touching = torch.tensor([math.atan2(1.31, 0.92) - theta2 / 2, theta2], dtype=torch.float64)
    clear = torch.zeros(2, dtype=torch.float64)  # along the x axis: 1.31 from obstacle 1, clearance > 4
    N = arm_problem.n_steps
    states = clear.repeat(N + 1, 3, 1)
    states[10:15, 1] = touching  # starts clear, touches for 5 steps
    states[:, 2] = touching  # touches from the start
    ev = Evaluation(0.0, 0.0, torch.zeros(1, 3), Trajectories(states, torch.zeros(N, 3, 2), torch.zeros(3)), 0.0)
    out = summarize(system_config("planar_arm", SCENARIO_B), arm_problem, ev)
    assert out["starts_in_contact"] == 1 and out["touching_trajectories"] == 1
    assert out["contact_fraction"] == pytest.approx((5 + N + 1) / (3 * (N + 1)))
    assert out["penalty_fraction"] == pytest.approx(out["contact_fraction"])
    # the last segment centre lies 1/500 short of the tip, on the centre: clearance 0.002 / 0.3
    assert out["min_clearance"] == pytest.approx(0.002 / 0.3, rel=1e-6)
    assert out["fk_configurations"] == 3 * (N + 1) and out["fk_seconds"] > 0


def test_closed_form_reward_derivatives_match_closed_form_planar_formula(arm_problem):
    theta = random_angles(40, seed=3)
    t = torch.zeros(40, dtype=torch.float64)
    (_, dg, d2g), (_, dgT, _) = closed_form_rewards(theta)
    torch.testing.assert_close(arm_problem.state_reward_gradient(t, theta), dg, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(arm_problem.terminal_reward_gradient(theta), dgT, rtol=1e-12, atol=1e-12)
    gradient, hessian = arm_problem.state_reward_derivatives(t, theta)
    torch.testing.assert_close(gradient, dg, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(hessian, d2g, rtol=1e-11, atol=1e-9)


def test_planning_problem_thins_the_world_points_to_the_narrowest_obstacle():
    """planning_spacing 0.5 radii of the 0.3 radius bumps along the arm's length 2: ceil(2 / 0.15) = 14 points,
    whose obstacle reward stays within 1 % of the largest; null, or a spacing finer than the points, plans on
    the problem itself."""
    from torchgc.systems.planar_arm import planning_problem

    config = system_config("planar_arm", SCENARIO_B)
    problem = build_problem("planar_arm", config)
    planner = planning_problem(config, problem)
    assert kinematics(config).interpolation.shape[0] == 500
    theta = random_angles(2000, seed=7)
    t = torch.zeros(2000, dtype=torch.float64)
    full, thinned = problem.state_reward(t, theta), planner.state_reward(t, theta)
    assert 0 < (full - thinned).abs().max() < 0.01 * full.abs().max()
    thin = system_config("planar_arm", dict(SCENARIO_B, n_points=14))
    torch.testing.assert_close(thinned, build_problem("planar_arm", thin).state_reward(t, theta), rtol=0, atol=0)
    for same in (dict(planning_spacing=None), dict(planning_spacing=0.001)):
        config = system_config("planar_arm", dict(SCENARIO_B, **same))
        assert planning_problem(config, problem) is problem
    with pytest.raises(ValueError, match="problem.planning_spacing"):
        build_problem("planar_arm", dict(SCENARIO_B, planning_spacing=0.0))


# No rpy offsets: pytorch-kinematics parses them in float32, so their rotations are orthogonal to ~1e-8 only.
SPATIAL_URDF = serial_urdf(
    "spatial", [("0 0 0.5", "0 0 1"), ("0.5 0 0", "0 1 0"), ("0.25 0.25 0", None), ("0.75 0 0", "1 0 1")]
)


@pytest.mark.parametrize("world_dim", [2, 3])
def test_pullback_matches_reverse_mode_and_pytorch_kinematics_jacobian(tmp_path, world_dim):
    import pytorch_kinematics as pk

    from torchgc.systems.planar_arm import ArmKinematics, load_chain

    urdf = tmp_path / "spatial.urdf"
    urdf.write_text(SPATIAL_URDF)
    chain = load_chain(str(urdf), "tip")
    arm = ArmKinematics(chain, 37, world_dim)
    theta = random_angles(12, d=3, seed=4)
    gen = torch.Generator().manual_seed(5)
    A = torch.randn(12, 37, world_dim, generator=gen, dtype=torch.float64)
    c = torch.randn(12, world_dim, generator=gen, dtype=torch.float64)
    # H = sum_j A_j . psi_j^2 + c . psi^3: gradients 2 A_j psi_j and 3 c psi^2
    ours = arm.pullback(theta, lambda p: 2 * A * p, lambda e: 3 * c * e**2)
    y = theta.clone().requires_grad_(True)
    H = (A * arm.world_points(y) ** 2).sum() + (c * arm.end_effector(y) ** 3).sum()
    torch.testing.assert_close(ours, torch.autograd.grad(H, y)[0], rtol=1e-12, atol=1e-12)
    # the gradient and Hessian of sum_j A_j . psi_j^2 (point Hessians diag(2 A_j)) against pullback and nested
    # forward mode through the FK
    gradient, hessian = arm.pullback_derivatives(theta, lambda p: (2 * A * p, torch.diag_embed(2 * A.expand_as(p))))
    points_only = arm.pullback(theta, lambda p: 2 * A * p)
    torch.testing.assert_close(gradient, points_only, rtol=1e-12, atol=1e-12)
    exact = jet(lambda y: (A * arm.world_points(y) ** 2).sum((1, 2)), theta, 2)[2]
    torch.testing.assert_close(hessian, exact, rtol=1e-11, atol=1e-11)
    # the end effector's rows of the geometric Jacobian
    J = pk.SerialChain.jacobian(chain, theta)[:, :world_dim]  # (B, w, d)
    for k, unit in enumerate(torch.eye(world_dim, dtype=torch.float64)):
        pulled = arm.pullback(theta, end_gradient=lambda e, unit=unit: unit.expand_as(e))
        torch.testing.assert_close(pulled, J[:, k], rtol=0, atol=1e-12)
