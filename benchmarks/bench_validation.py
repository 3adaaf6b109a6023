"""Benchmark: validating a 16-step ee_delta chunk, and warm- vs cold-started IK.

Run: ``.venv/bin/python benchmarks/bench_validation.py [--robot ur5] [--repeats 30]``

All figures come from this one process, after a warm-up (plant, contexts and the workspace
descriptor are built once per robot and cached), as medians over ``--repeats`` runs:

* ``validate_chunk``: the whole check (IK reachability warm-started along the chunk, joint
  limits and velocities, workspace, self-collision and clearance, repair).
* IK alone over the chunk's 16 targets, with the validator's solver (damped least squares on
  Drake's Jacobian, Drake ``InverseKinematics`` as fallback), seeded from the previous tick's
  solution (warm) or from the home configuration at every tick (cold).
* For reference, Drake's nonlinear ``InverseKinematics`` (``Robot.ik``, SNOPT via ``Solve``,
  position + orientation constraints) per tick, cold from home and warm from the previous tick.

Two chunks: one that starts at home, and one that starts mid-task (tool 0.23 m away from its
home position and turned 0.6 rad about z), where a cold start has further to go.
"""

from __future__ import annotations

import argparse

import numpy as np
from pydrake.math import RotationMatrix

from benchmarks.timing import time_call
from sim_eval.robots.plant import load_robot
from sim_eval.robots.registry import get_spec
from sim_eval.validation import integrate_ee_deltas, kinematics_for, rotvec_to_matrix, solve_ik_chain, validate_chunk

STEPS = 16
TARGET_MS = 20.0
TARGET_RATIO = 5.0


def median_ms(fn, repeats: int) -> float:
    return time_call(fn, repeats, warmup=1).median_s * 1e3


def chunk(steps: int = STEPS) -> np.ndarray:
    """Tool moves 1 cm/tick forward, 0.5 cm/tick down and turns 0.02 rad/tick about z; gripper
    closes half way."""
    a = np.zeros((steps, 7))
    a[:, 0], a[:, 2], a[:, 5] = 0.01, -0.005, 0.02
    a[:, 6] = np.where(np.arange(steps) < steps // 2, 1.0, 0.0)
    return a


def nlp_chain(robot, P, Rs, seed, warm: bool):
    q = np.asarray(seed, float)
    out = []
    for p, R in zip(P, Rs, strict=True):
        sol = robot.ik(
            p, seed=q, position_tolerance=5e-4, target_rotation=RotationMatrix(R), rotation_tolerance_rad=5e-3
        )
        out.append(sol)
        if warm and sol is not None:
            q = sol
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="ur5", help="an ee_delta robot of the registry (default ur5)")
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    spec = get_spec(args.robot)
    if spec.action_convention != "ee_delta":
        raise SystemExit(f"robot '{args.robot}' uses {spec.action_convention} actions; pick an ee_delta robot")
    kin = kinematics_for(args.robot)
    robot = load_robot(args.robot)
    a = chunk()

    p_home, R_home = kin.pose(kin.home)
    mid = kin.ik(p_home + np.array([0.05, 0.2, -0.1]), rotvec_to_matrix([0.0, 0.0, 0.6]) @ R_home, kin.home)
    if not mid.success:
        raise SystemExit(f"{args.robot}: cannot reach the mid-task start pose")
    scenarios = {"from home": kin.home.copy(), "mid-task": mid.q}

    print(
        f"robot {args.robot} ({spec.dof} joints, {spec.control_rate_hz:g} Hz), {STEPS}-step ee_delta chunk, "
        f"median of {args.repeats}"
    )
    ok_time, ratios = True, []
    for label, q0 in scenarios.items():
        res = validate_chunk(args.robot, a, q0)
        assert res.executable, res.violations
        p0, R0 = kin.pose(q0)
        P, Rs = integrate_ee_deltas(p0, R0, a[:, :6])
        _, warm_res = solve_ik_chain(kin, P, Rs, q0, warm_start=True)
        _, cold_res = solve_ik_chain(kin, P, Rs, kin.home, warm_start=False)
        assert all(r.success for r in warm_res) and all(r.success for r in cold_res)

        t_val = median_ms(lambda: validate_chunk(args.robot, a, q0), args.repeats)
        t_warm = median_ms(lambda: solve_ik_chain(kin, P, Rs, q0, warm_start=True), args.repeats)
        t_cold = median_ms(lambda: solve_ik_chain(kin, P, Rs, kin.home, warm_start=False), args.repeats)
        n_nlp = max(3, args.repeats // 5)
        t_nlp_cold = median_ms(lambda: nlp_chain(robot, P, Rs, kin.home, warm=False), n_nlp)
        t_nlp_warm = median_ms(lambda: nlp_chain(robot, P, Rs, q0, warm=True), n_nlp)
        it_w = np.mean([r.iterations for r in warm_res])
        it_c = np.mean([r.iterations for r in cold_res])

        print(f"\n[{label}]")
        print(
            f"  validate_chunk (warm-started IK, all checks)   {t_val:7.2f} ms/chunk   target <= {TARGET_MS:g} ms: "
            f"{'met' if t_val <= TARGET_MS else 'NOT met'}"
        )
        print(f"  IK, validator solver, warm (previous tick)     {t_warm:7.2f} ms/chunk   {it_w:.2f} iterations/tick")
        print(f"  IK, validator solver, cold (home every tick)   {t_cold:7.2f} ms/chunk   {it_c:.2f} iterations/tick")
        print(f"  IK, Drake InverseKinematics, cold (home)       {t_nlp_cold:7.2f} ms/chunk")
        print(f"  IK, Drake InverseKinematics, warm (previous)   {t_nlp_warm:7.2f} ms/chunk")
        r_same = t_cold / t_warm
        r_nlp = t_nlp_cold / t_warm
        print(
            f"  ratio cold/warm, same solver                   {r_same:7.1f}x   goal >= {TARGET_RATIO:g}x: "
            f"{'met' if r_same >= TARGET_RATIO else 'NOT met'}"
        )
        print(f"  ratio Drake IK cold / validator warm           {r_nlp:7.1f}x")
        print(f"  ratio Drake IK cold / Drake IK warm            {t_nlp_cold / t_nlp_warm:7.1f}x")
        ok_time &= t_val <= TARGET_MS
        ratios.append(r_same)
    print(
        f"\nsummary: validate <= {TARGET_MS:g} ms {'met' if ok_time else 'NOT met'}; same-solver cold/warm "
        f"ratios {', '.join(f'{r:.1f}x' for r in ratios)} (goal {TARGET_RATIO:g}x)"
    )


if __name__ == "__main__":
    main()
