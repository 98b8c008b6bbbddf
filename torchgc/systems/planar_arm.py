"""A kinematic serial arm among obstacles (paper VII-B, scenario B): forward kinematics by pytorch-kinematics.

Notation (problem.py for the problem's):

    d      joints; state theta: (B, d) joint angles, control u: (B, d) joint velocities (a = 0, b = I)
    F      frames of the serial chain, root to end link (fixed frames included)
    T      chain transforms from forward kinematics: (F, B, 4, 4); origins o_f(theta) = T[f, :, :w, 3]
    z      world points per configuration, evenly spaced by arc length along the skeleton o_0 o_1 ... o_{F-1}
    w      world dimension: that of the goal and the obstacle centres (2 for the planar arm)
    I      (z, F) fixed interpolation weights, so psi_j(theta) = sum_f I[j, f] o_f(theta): points (B, z, w)
    psi    the end effector, o_{F-1}(theta): (B, w)

    g(t, theta)  = obstacles(t, psi_j(theta)) + joint-limit penalty(theta)       (eq. 11, docs/scenarios.md B)
    g_T(theta)   = -(psi(theta) - x*)' Lambda (psi(theta) - x*)

With revolute joints the segment o_f o_{f+1} is rigid in frame f, so its length is the same in every
configuration and the points' arc lengths s_j = (j - 1/2) L / z are fixed along the arm.

Derivatives: the solver differentiates g and g_T by nested forward-mode ``torch.func.jvp``
(derivatives.jet). The FK is therefore always called with ``analytical_grad=False``: pytorch-kinematics'
default attaches a custom first-order backward that detaches the angles, which gives silently wrong
second derivatives under autograd (docs/stack.md). ``torch.func.vmap`` over the FK fails (it writes in
place); jet needs no vmap because the FK is already batched over configurations.

Controllers that need grad g and grad g_T at every step (the potential field) get them in closed form
(``ArmKinematics.pullback``): with revolute joints, joint k (axis a_k and position p_k in the world) moves
every origin after it by d o_f / d theta_k = a_k x (o_f - p_k), the geometric Jacobian, so a gradient F_f
with respect to the origins pulls back to d / d theta_k = a_k . sum_{f after k} (o_f - p_k) x F_f. That is
one FK and a few (F, B, 3) products, in place of a reverse-mode pass through the chain. iLQR (the
refinement) needs the Hessian at every step too: ``ArmKinematics.pullback_derivatives`` gives the gradient and
the Hessian from one FK and one evaluation of the obstacles, with the origins' second derivatives, in place of
2d more gradients by central differences.

Precision: pytorch-kinematics 0.10 parses URDF origins as float32 (urdf.py, _convert_transform), so moving
the chain to float64 keeps link offsets rounded to float32 (relative error ~1e-8 for lengths such as 0.7).
The shipped arm's unit links are exact; a chain whose lengths are not float32 numbers is accurate to ~1e-8.
"""

from __future__ import annotations

import importlib.resources
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from xml.etree import ElementTree

import torch
from torch import Tensor

from .. import rewards
from .._checks import scalar, vector
from ..problem import Problem, time_grid
from ..rewards import BoundaryPenalty
from .point_mass import ObstacleLine, goal_terms, obstacles

__all__ = [
    "Config",
    "JointLimits",
    "ArmKinematics",
    "load_chain",
    "kinematics",
    "build",
    "with_goals",
    "planning_problem",
    "clearance",
    "summarize",
]

Matrix = list[list[float]]

# An obstacle penalty rate above which a configuration counts as touching in summarize. For scenario B's
# bumps (alpha 1000, Sigma 0.09 I) a straight arm passing an obstacle's centre at distance r costs about
# 1000 * sqrt(0.09 pi) / 2 * exp(-r^2 / 0.09) = 266 exp(-r^2 / 0.09) per second: 1 is r = 0.71, clear by
# more than two standard radii.
PENALTY_THRESHOLD = 1.0


@dataclass
class JointLimits:
    """Virtual obstacles just outside [low, high] per joint (rewards.BoundaryPenalty):
    ``-weight * sum_i [exp(-((theta_i - low_i + offset) / width)^2) + exp(-((theta_i - high_i - offset) / width)^2)]``.
    """

    low: list[float]
    """each joint's lower limit, <= `high`"""
    high: list[float]
    """each joint's upper limit"""
    offset: float = 0.2
    """the bumps' centres lie at low - offset and high + offset"""
    width: float = 0.15
    """the bumps' width, > 0"""
    weight: float = 50.0
    """the bumps' weight, >= 0"""


@dataclass
class Config:
    """The ``problem:`` block of an arm config.

    ``urdf`` is a file path or the name of a file shipped in torchgc/assets; ``end_link`` names the link
    whose frame origin is the end effector (the chain runs from the URDF's root to it).
    """

    goal: list[float]
    """x*, the end effector's goal in world coordinates (1 to 3 entries: the world dimension)"""
    goal_weight: Matrix
    """Lambda, symmetric positive semidefinite: the terminal reward -(psi-x*)'Lambda(psi-x*) of the end effector
    psi"""
    control_cost: Matrix
    """q, d x d over the joint velocities, symmetric positive definite"""
    obstacles: list[ObstacleLine] = field(default_factory=list)
    """as `point_mass`'s (`problem.obstacles[i]`), in world coordinates, felt at the `n_points` world points"""
    joint_limits: JointLimits | None = None
    """virtual obstacles just outside each joint's range (`problem.joint_limits` below); `null`: none"""
    urdf: str = "planar_arm_2dof.urdf"
    """a path, or the name of a file in torchgc/assets"""
    end_link: str = "end_effector"
    """the link whose frame origin is the end effector psi; the chain runs from the URDF's root to it"""
    n_points: int = 500
    """segment centres evenly spaced by arc length along the links: the obstacles' world points; >= 1"""
    planning_spacing: float | None = 0.5
    """the refinement (`solver.refine`) plans on the arm with fewer world points, spaced at most this many 1/e radii
    sqrt(lambda_min(Sigma)) of the narrowest obstacle (never more than `n_points`); the policy is still evaluated with
    `n_points`. The points are a midpoint quadrature of the obstacles along the links: two per radius of the narrowest
    bump resolve it. `null`: plan with `n_points`"""
    horizon: float = 2.0
    """T, seconds"""
    dt: float = 0.01
    """the time step; T/dt must be an integer"""
    discount: float | None = None
    """the discount time constant tau (rewards weighted by e^(-t/tau)), > 0; `null`: no discounting"""


def _urdf_bytes(urdf: str) -> bytes:
    """The file's bytes (an XML declaration may name their encoding: the parser decodes them)."""
    path = Path(urdf)
    asset = importlib.resources.files("torchgc") / "assets" / urdf
    try:
        if path.is_file():
            return path.read_bytes()
        if asset.is_file():
            return asset.read_bytes()
    except OSError as e:
        raise ValueError(f"problem.urdf: cannot read {urdf!r}: {e.strerror or e}") from None
    shipped = sorted(p.name for p in (importlib.resources.files("torchgc") / "assets").iterdir())
    raise FileNotFoundError(
        f"problem.urdf: {urdf!r} is neither a file nor one of the URDFs shipped in torchgc/assets "
        f"({', '.join(shipped)})"
    )


# The joint types pytorch-kinematics reads (its urdf.JOINT_TYPE_MAP); a chain moves by its revolute ones.
_JOINT_TYPES = ("fixed", "revolute", "continuous", "prismatic")


def _check_urdf(data: bytes, urdf: str, end_link: str) -> None:
    """ValueError naming the file and what is missing, for what pytorch-kinematics assumes of a URDF without
    checking it (its own failures are tracebacks from inside its parser): XML whose root is <robot>, links,
    joints between defined links that form one tree, and a movable joint on the path from the root to
    ``end_link``."""
    try:
        robot = ElementTree.fromstring(data)
    except ElementTree.ParseError as e:
        raise ValueError(f"problem.urdf: {urdf!r} is not XML ({e})") from None
    if robot.tag != "robot":
        raise ValueError(f"problem.urdf: {urdf!r} is not a URDF: its root element is <{robot.tag}>, not <robot>")
    links = [link.get("name") for link in robot.findall("link")]
    if not links:
        raise ValueError(f"problem.urdf: {urdf!r} defines no <link>")
    if end_link not in links:
        raise ValueError(
            f"problem.end_link: {urdf!r} has no link {end_link!r}; its links: {', '.join(map(str, links))}"
        )
    parent_joint = {}  # child link -> (joint name, type, parent link)
    for joint in robot.findall("joint"):
        name, kind = joint.get("name"), joint.get("type")
        ends = [(tag, joint.find(tag)) for tag in ("parent", "child")]
        missing = [tag for tag, node in ends if node is None or node.get("link") is None]
        if missing:
            raise ValueError(f"problem.urdf: {urdf!r}: joint {name!r} has no <{missing[0]} link=...>")
        parent, child = (node.get("link") for _, node in ends)
        for link in (parent, child):
            if link not in links:
                raise ValueError(f"problem.urdf: {urdf!r}: joint {name!r} names link {link!r}, which is not defined")
        if kind not in _JOINT_TYPES:
            raise ValueError(
                f"problem.urdf: {urdf!r}: joint {name!r} has type {kind!r}; the arm reads {', '.join(_JOINT_TYPES)}"
            )
        if child in parent_joint:
            raise ValueError(
                f"problem.urdf: {urdf!r}: link {child!r} is the child of two joints ({parent_joint[child][0]!r} "
                f"and {name!r}); a URDF is a tree"
            )
        parent_joint[child] = (name, kind, parent)
    if not parent_joint:
        raise ValueError(f"problem.urdf: {urdf!r} has no movable joint: it defines no <joint>")
    roots = list(dict.fromkeys(p for _, _, p in parent_joint.values() if p not in parent_joint))
    if len(roots) != 1:
        found = f"{len(roots)} root links ({', '.join(roots)})" if roots else "no root link (its joints form a cycle)"
        raise ValueError(f"problem.urdf: {urdf!r} has {found}; its joints must form one tree")
    path, link = [], end_link  # the joints from end_link up to the root
    while link in parent_joint and len(path) <= len(parent_joint):
        name, kind, link = parent_joint[link]
        path.append(kind)
    if link != roots[0]:
        raise ValueError(f"problem.end_link: {end_link!r} is not connected to the root link {roots[0]!r} of {urdf!r}")
    if all(kind == "fixed" for kind in path):
        raise ValueError(
            f"problem.urdf: {urdf!r} has no movable joint between its root link {roots[0]!r} and "
            f"problem.end_link {end_link!r}"
        )


def load_chain(urdf: str, end_link: str, dtype: torch.dtype = torch.float64, device=None):
    """The serial chain from the URDF's root to ``end_link``, moved to ``dtype`` and ``device``.

    ``urdf`` is a file path or the name of a file shipped in torchgc/assets. A file that is not a URDF, or
    has no movable joint on the way to ``end_link``, raises ValueError naming the file and what is missing.
    pytorch-kinematics builds float32 chains on the CPU, and a float32 chain given float64 angles raises a
    dtype error, so the chain is moved explicitly.
    """
    import pytorch_kinematics as pk  # a few seconds at import: only the arm pays for it

    data = _urdf_bytes(urdf)
    _check_urdf(data, urdf, end_link)
    try:
        chain = pk.build_serial_chain_from_urdf(data, end_link)
    except Exception as e:  # what is left are its parser's errors on the file's values, e.g. origin xyz="1 x 0"
        raise ValueError(f"problem.urdf: {urdf!r} is not a valid URDF: {' '.join(str(e).split())}") from None
    return chain.to(dtype=dtype, device=torch.device(device) if device is not None else None)


class ArmKinematics:
    """World points along a serial chain's links and its end effector, batched over configurations.

    Args:
        chain: a pytorch-kinematics SerialChain with revolute (and fixed) joints only, already on the
            problem's dtype and device.
        n_points: z, the number of segment centres along the whole arm.
        world_dim: w, how many world coordinates the rewards see (2 for a planar arm in the xy plane).
    """

    def __init__(self, chain, n_points: int, world_dim: int):
        if n_points < 1 or not 1 <= world_dim <= 3:
            raise ValueError(f"ArmKinematics: need n_points >= 1 and world_dim in 1..3, got {n_points}, {world_dim}")
        if (chain.joint_type_indices == 2).any():
            raise ValueError(
                "ArmKinematics: the chain has prismatic joints; points along the links are placed by fixed arc "
                "length, which needs revolute joints (rigid links)"
            )
        self.chain = chain
        self.world_dim = world_dim
        self.n_joints = chain.n_joints
        # every frame of a serial chain is an ancestor of the end link, whose root-to-end path is the longest
        self.frames = max(chain.parents_indices, key=len)
        zero = torch.zeros(1, self.n_joints, dtype=chain.dtype, device=chain.device)
        origins = chain.forward_kinematics_tensor(zero, analytical_grad=False)[self.frames, 0, :3, 3]
        lengths = (origins[1:] - origins[:-1]).norm(dim=-1)  # (F-1,)
        self.length = float(lengths.sum())
        if self.length <= 0:
            raise ValueError("ArmKinematics: the chain has zero length; the URDF joints have no offsets")
        self.interpolation = self._interpolation(lengths, n_points)
        # joint k drives the frame at position joint_frames[k] of self.frames, about joint_axes[k] in that frame
        joints = sorted(
            (int(chain.joint_indices[f]), i) for i, f in enumerate(self.frames.tolist()) if chain.joint_type_indices[f]
        )
        self.joint_frames = torch.tensor([i for _, i in joints], device=chain.device)
        self.joint_axes = chain.axes[[k for k, _ in joints]]  # (d, 3)

    @staticmethod
    def _interpolation(lengths: Tensor, n_points: int) -> Tensor:
        """I: (z, F), psi_j = (1 - f) o_i + f o_{i+1} for the segment i holding arc length s_j."""
        ends = lengths.cumsum(0)
        s = (torch.arange(n_points, dtype=lengths.dtype, device=lengths.device) + 0.5) * ends[-1] / n_points
        # the first segment whose end reaches s_j: zero-length segments (coincident frames) are never picked
        seg = torch.searchsorted(ends, s).clamp_max(len(lengths) - 1)
        frac = (s - (ends[seg] - lengths[seg])) / lengths[seg]
        rows = torch.arange(n_points, device=lengths.device)
        weights = lengths.new_zeros(n_points, len(lengths) + 1)
        weights[rows, seg] = 1 - frac
        weights[rows, seg + 1] = frac
        return weights

    def transforms(self, theta: Tensor) -> Tensor:
        """T_f(theta), the world transforms of the frames root to end: (F, B, 4, 4)."""
        if theta.ndim != 2 or theta.shape[1] != self.n_joints:
            raise ValueError(f"ArmKinematics: angles must be (B, {self.n_joints}), got {tuple(theta.shape)}")
        return self.chain.forward_kinematics_tensor(theta, analytical_grad=False)[self.frames]

    def origins(self, theta: Tensor) -> Tensor:
        """o_f(theta): (F, B, w)."""
        return self.transforms(theta)[..., : self.world_dim, 3]

    def world_points(self, theta: Tensor) -> Tensor:
        """psi_j(theta): (B, z, w)."""
        return self._points(self.origins(theta))

    def _points(self, o: Tensor) -> Tensor:
        """The world points (B, z, w') of origins o (F, B, w'), as one product with a long inner dimension."""
        F, B, w = o.shape
        return (self.interpolation @ o.reshape(F, B * w)).reshape(-1, B, w).transpose(0, 1)

    def end_effector(self, theta: Tensor) -> Tensor:
        """psi(theta): (B, w)."""
        return self.origins(theta)[-1]

    def pullback(
        self,
        theta: Tensor,
        point_gradient: Callable[[Tensor], Tensor] | None = None,
        end_gradient: Callable[[Tensor], Tensor] | None = None,
    ) -> Tensor:
        """grad_theta h for h(theta) = H(psi_1(theta), ..., psi_z(theta), psi(theta)), in closed form: (B, d).

        Args:
            theta: (B, d) angles.
            point_gradient: dH / dpsi_j as a function of the world points, (B, z, w) -> (B, z, w).
            end_gradient: dH / dpsi as a function of the end effector, (B, w) -> (B, w).
        """
        T = self.transforms(theta)
        o = T[..., :3, 3]  # (F, B, 3): the cross products need the third coordinate
        w = self.world_dim
        forces = o.new_zeros(o.shape[0], o.shape[1], w)  # F_f = dH / do_f
        if point_gradient is not None:
            forces = forces + self._forces(point_gradient(self._points(o[..., :w])))
        if end_gradient is not None:
            forces[-1] = forces[-1] + end_gradient(o[-1, :, :w])
        forces = torch.nn.functional.pad(forces, (0, 3 - w))
        # suffix sums over the frames from each joint's own to the end of the chain
        tail_force = forces.flip(0).cumsum(0).flip(0)[self.joint_frames]  # (d, B, 3)
        tail_moment = torch.linalg.cross(o, forces).flip(0).cumsum(0).flip(0)[self.joint_frames]
        p = o[self.joint_frames]  # joint positions
        axes = torch.einsum("kbij,kj->kbi", T[self.joint_frames, :, :3, :3], self.joint_axes)
        return (axes * (tail_moment - torch.linalg.cross(p, tail_force))).sum(-1).mT

    def _forces(self, point_gradient: Tensor) -> Tensor:
        """F_f = sum_j I[j, f] dH / dpsi_j: (F, B, w) from (B, z, w)."""
        B, z, w = point_gradient.shape
        return (self.interpolation.T @ point_gradient.transpose(0, 1).reshape(z, B * w)).reshape(-1, B, w)

    def pullback_derivatives(
        self, theta: Tensor, point_derivatives: Callable[[Tensor], tuple[Tensor, Tensor]]
    ) -> tuple[Tensor, Tensor]:
        """The gradient (B, d) and Hessian (B, d, d) of h(theta) = sum_j phi(psi_j(theta)), in closed form from
        the world points' dphi / dpsi_j and d^2 phi / dpsi_j^2, (B, z, w) -> ((B, z, w), (B, z, w, w)):

            d^2 h / dtheta_k dtheta_l = sum_j J_jk' phi''_j J_jl + sum_f F_f . d^2 o_f / dtheta_k dtheta_l.

        A revolute joint k moves a point after it by J_jk = a_k x (psi_j - p_k) (zero for a point before it,
        and a point on the segment ending at p_k only by its share of the frames after k). For joint k at or
        before joint l, a_k and p_k do not move with theta_l, so d^2 o_f / dtheta_k dtheta_l =
        a_k x (a_l x (o_f - p_l)) for the frames f from l's on, and the second term is a_k . m_l with
        m_l = sum_f (a_l x (o_f - p_l)) x F_f. The gradient is that of ``pullback``, sum_f F_f . (a_k x (o_f - p_k)).
        """
        T = self.transforms(theta)
        o = T[..., :3, 3]  # (F, B, 3)
        w, d = self.world_dim, self.n_joints
        grad, hess = point_derivatives(self._points(o[..., :w]))
        forces = torch.nn.functional.pad(self._forces(grad), (0, 3 - w))  # (F, B, 3)
        axes = torch.einsum("kbij,kj->kbi", T[self.joint_frames, :, :3, :3], self.joint_axes)  # (d, B, 3)
        p = o[self.joint_frames]  # (d, B, 3)
        after = torch.arange(o.shape[0], device=o.device)[None, :] >= self.joint_frames[:, None]  # (d, F)
        J, m, gradient = [], [], []
        for k in range(d):
            share = self.interpolation * after[k]  # (z, F): each point's weights on the frames joint k moves
            # sum_f I_jf [f from k's on] (o_f - p_k): (B, z, 3)
            moved = self._points(o * after[k][:, None, None]) - share.sum(1)[None, :, None] * p[k][:, None]
            J.append(torch.linalg.cross(axes[k][:, None].expand_as(moved), moved)[..., :w])  # (B, z, w)
            lever = torch.linalg.cross(axes[k].expand_as(o), o - p[k]) * after[k][:, None, None]  # (F, B, 3)
            m.append(torch.linalg.cross(lever, forces).sum(0))  # (B, 3)
            gradient.append((lever * forces).sum((0, 2)))  # (B,)
        J = torch.stack(J, -1)  # (B, z, w, d)
        H = torch.einsum("bzvk,bzvu,bzul->bkl", J, hess, J)
        S = torch.einsum("kbi,lbi->bkl", axes, torch.stack(m))  # S[b, k, l] = a_k . m_l
        upper = torch.triu(torch.ones(d, d, dtype=torch.bool, device=o.device))
        S = torch.where(upper, S, S.mT)  # the formula holds for k <= l; the Hessian is symmetric
        return torch.stack(gradient, -1), H + S


def kinematics(config: Config, dtype: torch.dtype = torch.float64, device=None) -> ArmKinematics:
    """The arm's kinematics for a config (the world dimension is that of the goal)."""
    if config.n_points < 1 or not 1 <= len(config.goal) <= 3:
        raise ValueError(
            f"problem.n_points must be >= 1 and problem.goal a 1-, 2- or 3-D world point, got {config.n_points} "
            f"and {config.goal!r}"
        )
    chain = load_chain(config.urdf, config.end_link, dtype, device)
    try:
        return ArmKinematics(chain, config.n_points, len(config.goal))
    except ValueError as e:  # a chain the arm cannot use (prismatic joints, zero length): the file is at fault
        raise ValueError(f"problem.urdf: {config.urdf!r}: {str(e).removeprefix('ArmKinematics: ')}") from None


def build(config: Config, dtype=torch.float64, device="cpu") -> Problem:
    f = dict(dtype=dtype, device=device)
    arm = kinematics(config, dtype, device)
    d = arm.n_joints
    goal, q = goal_terms(config, d, dtype, device)
    obs = obstacles(config, dtype, device)
    if config.planning_spacing is not None:
        scalar("problem.planning_spacing", config.planning_spacing, 0.0)
    limits = None
    if config.joint_limits is not None:
        jl = config.joint_limits
        low = vector("problem.joint_limits.low", jl.low, d, **f)
        high = vector("problem.joint_limits.high", jl.high, d, **f)
        if (low > high).any():
            raise ValueError(f"problem.joint_limits: low must be <= high per joint, got {jl.low} and {jl.high}")
        scalar("problem.joint_limits.offset", jl.offset)
        scalar("problem.joint_limits.width", jl.width, 0.0)
        scalar("problem.joint_limits.weight", jl.weight, 0.0, strict=False)
        limits = BoundaryPenalty(low, high, jl.offset, jl.width, jl.weight)

    def state_reward(t: Tensor, theta: Tensor) -> Tensor:
        g = obs(t, arm.world_points(theta)) if obs is not None else theta.new_zeros(theta.shape[0])
        return g + limits(theta) if limits is not None else g

    def state_reward_gradient(t: Tensor, theta: Tensor) -> Tensor:
        grad = limits.gradient(theta) if limits is not None else torch.zeros_like(theta)
        return grad + arm.pullback(theta, point_gradient=lambda p: obs.gradient(t, p)) if obs is not None else grad

    def state_reward_derivatives(t: Tensor, theta: Tensor) -> tuple[Tensor, Tensor]:
        g = limits.gradient(theta) if limits is not None else torch.zeros_like(theta)
        H = limits.hessian(theta) if limits is not None else theta.new_zeros(theta.shape[0], d, d)
        if obs is None:
            return g, H
        g_obs, H_obs = arm.pullback_derivatives(theta, lambda p: obs.derivatives(t, p))
        return g + g_obs, H + H_obs

    eye = torch.eye(d, **f)
    return Problem(
        state_dim=d,
        drift=torch.zeros_like,
        control_matrix=lambda x: eye.expand(x.shape[0], d, d),
        control_cost=q,
        state_reward=state_reward,
        terminal_reward=lambda theta: goal(arm.end_effector(theta)),
        horizon=config.horizon,
        dt=config.dt,
        discount=config.discount,
        reward_depends_on_time=obs is not None and obs.moving,
        state_reward_gradient=state_reward_gradient,
        terminal_reward_gradient=lambda theta: arm.pullback(theta, end_gradient=goal.gradient),
        state_reward_derivatives=state_reward_derivatives,
        name="planar_arm",
    )


def planning_problem(config: Config, problem: Problem) -> Problem:
    """The problem the refinement plans on (torchgc.refine; the runner's system hook): ``problem`` (built from
    ``config``) with its world points thinned to ``config.planning_spacing`` radii of the narrowest obstacle.
    The obstacles' cost is linear in the points, and iLQR evaluates it, its gradient and its Hessian at every
    step of every data start."""
    obs = obstacles(config, problem.dtype, problem.device)
    if config.planning_spacing is None or obs is None:
        return problem
    radius = float(torch.linalg.eigvalsh(obs.precisions).max().rsqrt())  # Sigma's smallest eigenvalue, square-rooted
    length = kinematics(config, problem.dtype, problem.device).length
    n = min(config.n_points, math.ceil(length / (config.planning_spacing * radius)))
    return problem if n == config.n_points else build(replace(config, n_points=n), problem.dtype, problem.device)


def with_goals(problem: Problem, config: Config, goals: list[list[float]]) -> Problem:
    """``problem`` (built from ``config``) with one terminal reward per end-effector goal in ``goals`` (G, w)
    (``torchgc.rewards.with_goals``): G problems solved in one backward pass."""
    arm = kinematics(config, problem.dtype, problem.device)
    weight = torch.tensor(config.goal_weight, dtype=problem.dtype, device=problem.device)
    return rewards.with_goals(problem, goals, weight, arm.end_effector)


def clearance(obs, t: Tensor, points: Tensor) -> Tensor:
    """The arm's clearance from the obstacles, for its world points (B, z, w) at times t (B,): min over
    points j and obstacles i of the Mahalanobis
    distance sqrt((psi_j - mu_i)' Sigma_i^{-1} (psi_j - mu_i)), shape (B,). Below 1 the arm is within one
    standard radius of an obstacle's centre (its bump exceeds e^{-1}): that is what "touching" means here."""
    bumps = obs.bumps(t, points)  # (B, z, n)
    return torch.sqrt(-torch.log(bumps.amax(dim=(1, 2)).clamp_min(torch.finfo(points.dtype).tiny)))


def summarize(config: Config, problem: Problem, evaluation) -> dict[str, float]:
    """Obstacle contact along a method's trajectories (the runner's system hook) and the FK time it took.

    contact_fraction: share of all trajectory points (steps n = 0..N, every start) with clearance < 1;
    penalty_fraction: share with an obstacle penalty -sum_i alpha_i mean_j bump_i above PENALTY_THRESHOLD;
    starts_in_contact: starts already touching at t = 0 (the start grid covers configurations inside
    obstacles); touching_trajectories: trajectories that start clear and touch later; min_clearance: the
    smallest clearance along those that start clear; fk_seconds: forward kinematics of every trajectory point.
    """
    obs = obstacles(config, problem.dtype, problem.device)
    if obs is None:
        return {}
    arm = kinematics(config, problem.dtype, problem.device)
    states = evaluation.trajectories.states  # (N+1, B, d)
    times = time_grid(problem)
    fk_seconds = 0.0
    rows, penalties = [], []
    for n in range(states.shape[0]):  # one step at a time: all points at once would need gigabytes
        begin = time.perf_counter()
        points = arm.world_points(states[n])
        fk_seconds += time.perf_counter() - begin
        t = times[n].expand(states.shape[1])
        rows.append(clearance(obs, t, points))
        penalties.append(-obs(t, points))
    c = torch.stack(rows)  # (N+1, B)
    free = c[0] >= 1
    later = c[1:, free]
    return {
        "contact_fraction": float((c < 1).to(c.dtype).mean()),
        "penalty_fraction": float((torch.stack(penalties) > PENALTY_THRESHOLD).to(c.dtype).mean()),
        "starts_in_contact": int((~free).sum()),
        "touching_trajectories": int((later < 1).any(0).sum()),
        "min_clearance": float(later.min()) if later.numel() else math.inf,
        "fk_seconds": fk_seconds,
        "fk_configurations": int(c.numel()),
    }
