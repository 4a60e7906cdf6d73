"""The leg solver against independent oracles: the closed-form leg and forward kinematics by rotation matrices for
reachable targets, a dense search polished by scipy for the closest point to unreachable ones; both the closed-form
fast path and the general path (constrained FABRIK and its Newton finish), on the spider and on chains with no
closed form; and the invariants for any target."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.ik_oracle import chain_feet, closed_form, closest_point, feet_of, foot_of, spider_options
from tether.planners.gait.config import JointOptions, build_chains, seed_angles
from tether.planners.gait.fabrik import Chains, forward_kinematics, reach
from tether.planners.gait.ik import MAX_TARGET_MM, REACHED_MM, Solver

OPTIONS = spider_options()
LEGS = list(OPTIONS.legs)
CHAINS = build_chains(OPTIONS)
SEED = seed_angles(OPTIONS)
FAST = Solver(CHAINS)
GENERAL = Solver(CHAINS, closed_form=False)
PATHS = {"closed form": True, "FABRIK": False}
#: The spider's leg with its femur and tibia axes tilted 0.1 rad: no closed form, only the general path.
TILTED = [JointOptions(name="coxa", rotation_axis=(0, 0, 1), bone_mm=(30, 0, 0), min_rad=-0.8, max_rad=0.8),
          JointOptions(name="femur", rotation_axis=(0.1, -1, 0), bone_mm=(80, 8, 0), min_rad=-1.2, max_rad=1.4,
                       seed_rad=0.5),
          JointOptions(name="tibia", rotation_axis=(0.1, -1, 0), bone_mm=(110, 11, 0), min_rad=-2.2, max_rad=0.4,
                       seed_rad=-1.5)]
#: A 4-joint leg: a coxa and three joints in the vertical plane (redundant: many solutions per target), on six legs.
FOUR = [JointOptions(name="a", rotation_axis=(0, 0, 1), bone_mm=(20, 0, 0), min_rad=-1, max_rad=1),
        JointOptions(name="b", rotation_axis=(0, -1, 0), bone_mm=(50, 0, 0), min_rad=-1.5, max_rad=1.5),
        JointOptions(name="c", rotation_axis=(0, -1, 0), bone_mm=(40, 0, 0), min_rad=-2, max_rad=0.2, seed_rad=-0.8),
        JointOptions(name="d", rotation_axis=(0, -1, 0), bone_mm=(30, 0, 0), min_rad=-2, max_rad=0.2, seed_rad=-0.8)]


def legs_of(joints: list[JointOptions], count: int = 4) -> Chains:
    """``count`` copies of a chain, mounted around a body 50 mm in radius, pointing out."""
    yaw = np.linspace(0, 2 * np.pi, count, endpoint=False) + np.pi / 4
    return Chains(root=np.column_stack([50 * np.cos(yaw), 50 * np.sin(yaw), np.zeros(count)]),
                  frame=np.array([[[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]] for a in yaw]),
                  axis=np.tile([np.array(j.rotation_axis) / np.linalg.norm(j.rotation_axis) for j in joints],
                               (count, 1, 1)),
                  bone=np.tile([j.bone_mm for j in joints], (count, 1, 1)).astype(float),
                  lower=np.tile([j.min_rad for j in joints], (count, 1)),
                  upper=np.tile([j.max_rad for j in joints], (count, 1)))


def seeds_of(joints: list[JointOptions], count: int = 4) -> np.ndarray:
    return np.tile([j.seed_rad for j in joints], (count, 1))


#: Chains by name, each with its seed angles.
CHAIN_KINDS = {"spider": (CHAINS, SEED), "tilted": (legs_of(TILTED), seeds_of(TILTED)),
               "four joints": (legs_of(FOUR, 6), seeds_of(FOUR, 6))}


def chains_of(kind: str) -> Chains:
    return CHAIN_KINDS[kind][0]


def oracle_feet(chains: Chains, leg: int, angles: np.ndarray) -> np.ndarray:
    return chain_feet(chains.root[leg], chains.frame[leg], chains.axis[leg], chains.bone[leg], angles)


def grid_angles(chains: Chains, levels: int) -> np.ndarray:
    """Every combination of ``levels`` angles per joint, each joint's limits included."""
    axes = [np.linspace(lo, hi, levels) for lo, hi in zip(chains.lower[0], chains.upper[0], strict=True)]
    return np.array(list(itertools.product(*axes)))


def solve_many(legs: Chains, seed: np.ndarray, angles: np.ndarray, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Targets: the feet of ``angles`` (N, J) on every leg, all solved in one call from each leg's ``seed``.
    Returns the targets (N * L, 3) and the solution's angles, leg by leg within each row of ``angles``."""
    chains = legs.take(np.tile(np.arange(legs.count), len(angles)))
    target = forward_kinematics(chains, np.repeat(angles, legs.count, axis=0))[:, -1]
    solution = Solver(chains, closed_form=closed).solve(target, np.tile(seed, (len(angles), 1)))
    assert np.all(solution.angles >= chains.lower) and np.all(solution.angles <= chains.upper)
    return target, solution.angles


# ----- reachable targets: every one, within 0.1 mm --------------------------------------------------------------


@pytest.mark.parametrize("path", PATHS)
def test_a_dense_grid_over_the_whole_joint_space_is_reached(path: str) -> None:
    """The feet of 13 angles per joint, limits included (2,197 poses per leg, 8,788 targets): every one reached
    within 0.1 mm by the closed form's forward kinematics, from the configured seed."""
    target, angles = solve_many(CHAINS, SEED, grid_angles(CHAINS, 13), PATHS[path])
    worst = 0.0
    for i, leg in enumerate(LEGS):
        feet = feet_of(OPTIONS, leg, angles[i::4])
        worst = max(worst, float(np.linalg.norm(feet - target[i::4], axis=1).max()))
    assert worst < REACHED_MM


def oracle_solutions(leg: str, target: np.ndarray) -> list[np.ndarray]:
    """The closed form's four solutions (coxa toward the foot or away, knee up or down) within the limits, in the
    order the seed prefers: toward before away, knee up before down."""
    every = [closed_form(OPTIONS, leg, target, knee_up=up, behind=behind) for behind in (False, True)
             for up in (True, False)]
    return [q for q in every if np.all(q >= CHAINS.lower[0] - 1e-9) and np.all(q <= CHAINS.upper[0] + 1e-9)]


def test_the_closed_form_path_keeps_the_seeds_knee_branch() -> None:
    """The fast path gives exactly the oracle's first solution within the limits in the seed's order: the knee up
    (the seed's branch) wherever the limits allow it."""
    target, angles = solve_many(CHAINS, SEED, grid_angles(CHAINS, 11), True)
    knee_up = 0
    for k in range(len(target)):
        if np.hypot(*(target[k, :2] - CHAINS.root[k % 4, :2])) < 5.0:
            continue  # the foot near the coxa axis: the coxa angle is ill-conditioned, the grid test covers it
        solutions = oracle_solutions(LEGS[k % 4], target[k])
        np.testing.assert_allclose(angles[k], solutions[0], atol=1e-6)
        knee_up += bool(solutions[0][2] < 0)
    assert knee_up > 0.5 * len(target)


@pytest.mark.parametrize("path", PATHS)
@settings(max_examples=150, deadline=None)
@given(leg=st.integers(0, 3), fractions=st.tuples(*(st.floats(0.0, 1.0),) * 3))
def test_any_legal_angles_are_reached(path: str, leg: int, fractions: tuple[float, float, float]) -> None:
    """hypothesis: any angles within the limits; the solver's angles put the foot (by the closed form) on their
    foot within 0.1 mm, and are one of the closed form's solutions (exactly, on the fast path; on the general path
    FABRIK may stop within its 0.01 mm tolerance, which near a straight knee is a few hundredths of a radian)."""
    q = CHAINS.lower[leg] + np.array(fractions) * (CHAINS.upper[leg] - CHAINS.lower[leg])
    targets = forward_kinematics(CHAINS, SEED)[:, -1]
    targets[leg] = forward_kinematics(CHAINS, np.tile(q, (4, 1)))[leg, -1]
    solution = (FAST if PATHS[path] else GENERAL).solve(targets, SEED)
    name = LEGS[leg]
    assert np.linalg.norm(foot_of(OPTIONS, name, solution.angles[leg]) - targets[leg]) < REACHED_MM
    if np.hypot(*(targets[leg, :2] - CHAINS.root[leg, :2])) > 5.0:
        off = min(np.abs(solution.angles[leg] - b).max() for b in oracle_solutions(name, targets[leg]))
        assert off < (1e-6 if PATHS[path] else 0.05)


@pytest.mark.parametrize("kind", ["tilted", "four joints"])
def test_chains_without_a_closed_form_reach_every_grid_target(kind: str) -> None:
    """The general path on chains the closed form does not cover, checked by forward kinematics from rotation
    matrices: every target of a grid over the whole joint space (limits included) is reached within 0.1 mm."""
    chains, seed = CHAIN_KINDS[kind]
    assert Solver(chains).fast is None
    target, angles = solve_many(chains, seed, grid_angles(chains, 9 if chains.joints == 3 else 4), False)
    for i in range(chains.count):
        error = np.linalg.norm(oracle_feet(chains, i, angles[i::chains.count]) - target[i::chains.count], axis=1)
        assert error.max() < REACHED_MM


def test_the_issues_misses_are_reached() -> None:
    """Feet the solver used to miss by up to 66.6 mm: the femur at its minimum with the foot under the body."""
    for q in ([0.8, -1.2, -2.2], [-0.5, -1.2, -1.9], [0.3, -1.1, -2.2]):
        target = forward_kinematics(CHAINS, np.tile(q, (4, 1)))[:, -1]
        for solver in (FAST, GENERAL):
            assert solver.solve(target, SEED).error_mm.max() < REACHED_MM


def test_forward_kinematics_matches_the_oracles() -> None:
    rng = np.random.default_rng(3)
    for _ in range(100):
        q = rng.uniform(CHAINS.lower, CHAINS.upper)
        feet = forward_kinematics(CHAINS, q)[:, -1]
        for i, leg in enumerate(LEGS):
            np.testing.assert_allclose(feet[i], foot_of(OPTIONS, leg, q[i]), atol=1e-9)
    chains = legs_of(TILTED)
    q = rng.uniform(chains.lower, chains.upper)
    for i in range(4):
        np.testing.assert_allclose(forward_kinematics(chains, q)[i, -1], oracle_feet(chains, i, q[i:i + 1])[0],
                                   atol=1e-9)


# ----- unreachable targets: the true closest point, within 1 mm ---------------------------------------------------


@functools.cache
def unreachable_cases(kind: str, count: int) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """(target, distance, closest point) for leg 0 of a chain in CHAIN_KINDS, by the oracle: targets anywhere
    around the leg and targets a little outside its reach (a reachable foot pushed off by up to 60 mm), keeping
    those out of reach."""
    chains = chains_of(kind)
    rng = np.random.default_rng(len(kind))
    cases = []
    while len(cases) < count:
        if len(cases) % 2:
            target = chains.root[0] + rng.uniform(-350.0, 350.0, 3)
        else:
            foot = oracle_feet(chains, 0, rng.uniform(chains.lower[0], chains.upper[0])[None])[0]
            target = foot + rng.normal(size=3) * rng.uniform(1.0, 60.0)
        distance, point = closest_point(lambda q: oracle_feet(chains, 0, q), chains.lower[0], chains.upper[0],
                                        target, levels=41 if chains.joints == 3 else 13)
        if distance > 0.5:
            cases.append((target, distance, point))
    return cases


@pytest.mark.parametrize(("kind", "path"), [("spider", "closed form"), ("spider", "FABRIK"), ("tilted", "FABRIK"),
                                            ("four joints", "FABRIK")])
def test_an_unreachable_target_ends_at_the_true_closest_point(kind: str, path: str) -> None:
    """Against the oracle (every local minimum of a dense grid over the joint ranges, polished by L-BFGS-B): the
    solver's foot is within 1 mm of the closest reachable point, and never farther than it from the target by more
    than 0.01 mm."""
    chains, seed = chains_of(kind), CHAIN_KINDS[kind][1]
    solver = Solver(chains, closed_form=PATHS[path])
    for target, distance, point in unreachable_cases(kind, 40 if kind == "spider" else 12):
        solution = solver.solve(np.tile(target, (chains.count, 1)), seed)
        assert not solution.reached[0]
        assert solution.error_mm[0] <= distance + 0.01
        assert np.linalg.norm(solution.foot[0] - point) < 1.0


@settings(max_examples=50, deadline=None)
@given(st.floats(0.0, 2 * np.pi), st.floats(-0.6, 0.6), st.floats(1.05, 3.0))
def test_a_target_beyond_reach_is_flagged_with_the_closest_point(azimuth: float, elevation: float,
                                                                 stretch: float) -> None:
    """A target beyond the straight leg in a direction the servos can point: the closest reachable point is the
    stretched leg pointing at it (the foot at full length along the line from the femur joint)."""
    yaw = OPTIONS.legs["leg1"].mount_yaw_rad
    coxa = np.clip(np.sin(azimuth) * 0.7, -0.7, 0.7)
    hip = CHAINS.root[0] + 30.0 * np.array([np.cos(yaw + coxa), np.sin(yaw + coxa), 0.0])
    direction = np.array([np.cos(yaw + coxa) * np.cos(elevation), np.sin(yaw + coxa) * np.cos(elevation),
                          np.sin(elevation)])
    target = np.tile(hip + stretch * 190.0 * direction, (4, 1))
    closest = hip + 190.0 * direction
    for solver in (FAST, GENERAL):
        solution = solver.solve(target, SEED)
        assert not solution.reached[0]
        assert np.linalg.norm(solution.foot[0] - closest) < 1e-3
        assert solution.error_mm[0] == pytest.approx(np.linalg.norm(target[0] - closest), abs=1e-3)


# ----- invariants ------------------------------------------------------------------------------------------------

finite = st.floats(-400.0, 400.0, allow_nan=False)


@pytest.mark.parametrize("path", PATHS)
@settings(max_examples=50, deadline=None)
@given(points=st.lists(st.tuples(finite, finite, finite), min_size=4, max_size=4))
def test_any_target_keeps_limits_and_bones(path: str, points: list[tuple[float, float, float]]) -> None:
    target = np.array(points)
    solution = (FAST if PATHS[path] else GENERAL).solve(target, SEED)
    assert np.all(solution.angles >= CHAINS.lower) and np.all(solution.angles <= CHAINS.upper)
    bones = np.linalg.norm(np.diff(solution.joints, axis=1), axis=2)
    np.testing.assert_allclose(bones, CHAINS.length, rtol=1e-9)
    np.testing.assert_allclose(solution.joints, forward_kinematics(CHAINS, solution.angles), atol=1e-9)
    np.testing.assert_allclose(solution.foot, solution.joints[:, -1], atol=1e-9)
    np.testing.assert_allclose(solution.error_mm, np.linalg.norm(solution.foot - target, axis=1), atol=1e-9)
    assert np.array_equal(solution.reached, solution.error_mm <= REACHED_MM)
    # The point it returns is reachable: solving for it again gets there (issue 21: 43 of 60 such missed).
    assert (FAST if PATHS[path] else GENERAL).solve(solution.foot, SEED).error_mm.max() < REACHED_MM


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e308, -2 * MAX_TARGET_MM])
def test_a_target_out_of_range_is_refused(bad: float) -> None:
    target = forward_kinematics(CHAINS, SEED)[:, -1]
    target[2, 1] = bad
    for solver in (FAST, GENERAL):
        with pytest.raises(ValueError, match="foot targets must"):
            solver.solve(target, SEED)


@pytest.mark.parametrize("path", PATHS)
def test_the_seed_picks_the_knee_branch(path: str) -> None:
    solver = FAST if PATHS[path] else GENERAL
    target = forward_kinematics(CHAINS, np.tile([0.1, -0.2, 0.3], (4, 1)))[:, -1]  # knee slightly down
    down = solver.solve(target, np.tile([0.0, -0.3, 0.3], (4, 1)))
    assert down.reached.all() and np.all(down.angles[:, 2] > 0)
    up = solver.solve(target, SEED)
    assert up.reached.all() and np.all(up.angles[:, 2] < 0)


def test_fabrik_runs_the_thesis_ten_iterations_with_an_early_exit() -> None:
    target = forward_kinematics(CHAINS, np.tile([0.2, 0.3, -1.4], (4, 1)))[:, -1]
    assert reach(CHAINS, target, SEED)[1] <= 10
    assert reach(CHAINS, target, SEED, iterations=3, tolerance_mm=1e-12)[1] == 3
    warm = GENERAL.solve(target, SEED)
    assert reach(CHAINS, target, warm.angles)[1] == 0  # already there
    assert FAST.solve(target, SEED).iterations == 0  # the closed form needs none
