"""Revolve2 1.2.4 side of bench/bench_revolve2.py: runs INSIDE the Revolve2 venv (not mjxevo's).

Builds N random V1 bodies (core + bricks + active hinges, --modules modules each, core
included, no two modules in one grid cell), gives each Revolve2's random-weight CPG brain
(BrainCpgNetworkNeighborRandom), and simulates them on a flat plane with Revolve2's
LocalSimulator (headless, num_simulators=P) under the CI group's standard batch parameters
(make_standard_batch_parameters; only simulation_time is passed).  Wall time of the whole
simulate_scenes call (scene conversion, process pool, simulation, state sampling) -> JSON.

    /tmp/rv2/bin/python bench/revolve2_side.py --n 16 --processes 2 --seconds 30 --out /tmp/rv2.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from importlib.metadata import version

import mujoco
import numpy as np
from revolve2.modular_robot import ModularRobot
from revolve2.modular_robot.body import RightAngles
from revolve2.modular_robot.body.base import ActiveHinge, Body
from revolve2.modular_robot.body.v1 import ActiveHingeV1, BodyV1, BrickV1
from revolve2.modular_robot.brain.cpg import BrainCpgNetworkNeighborRandom
from revolve2.modular_robot_simulation import ModularRobotScene, simulate_scenes
from revolve2.simulators.mujoco_simulator import LocalSimulator
from revolve2.standards import terrains
from revolve2.standards.fitness_functions import xy_displacement
from revolve2.standards.simulation_parameters import make_standard_batch_parameters

# A body plan: list of (parent index in plan order (0 = core), attachment index, kind, rotation).
Plan = list[tuple[int, int, str, float]]


def build(plan: Plan) -> tuple[BodyV1, list]:
    body = BodyV1()
    modules = [body.core_v1]
    for parent, slot, kind, rot in plan:
        m = BrickV1(rot) if kind == "brick" else ActiveHingeV1(rot)
        modules[parent].set_child(m, slot)
        modules.append(m)
    return body, modules


def random_plan(rng: np.random.Generator, n_modules: int, brick_probability: float = 0.5) -> Plan:
    """Grow one module at a time at a uniformly drawn free slot; a draw that would put two
    modules in one grid cell (Body.grid_position) is rejected and redrawn."""
    plan: Plan = []
    tries = 0
    while len(plan) + 1 < n_modules and tries < 1000:
        tries += 1
        _, modules = build(plan)
        slots = [(i, s) for i, m in enumerate(modules) for s in m.attachment_points if s not in m.children]
        if not slots:
            break
        parent, slot = slots[int(rng.integers(len(slots)))]
        kind = "brick" if rng.random() < brick_probability else "hinge"
        rot = float([RightAngles.DEG_0, RightAngles.DEG_90][int(rng.integers(2))].value)
        candidate = plan + [(parent, slot, kind, rot)]
        _, cm = build(candidate)
        cells = {tuple(int(round(c)) for c in Body.grid_position(m)) for m in cm}
        if len(cells) == len(cm):
            plan = candidate
    return plan


def random_robot(rng: np.random.Generator, n_modules: int) -> tuple[ModularRobot, int]:
    while True:
        body, modules = build(random_plan(rng, n_modules))
        hinges = body.find_modules_of_type(ActiveHinge)
        if hinges:  # a CPG brain needs at least one hinge
            return ModularRobot(body, BrainCpgNetworkNeighborRandom(body, rng)), len(modules)


def model_summary(robot: ModularRobot, timestep: float) -> dict:
    """MjOption and sizes of the MjModel Revolve2 compiles for one robot (private helper of
    revolve2's simulator, used only to report what it sets; the timed path does not call it)."""
    try:
        from revolve2.simulators.mujoco_simulator._scene_to_model import scene_to_model

        s = ModularRobotScene(terrain=terrains.flat())
        s.add_robot(robot)
        m, _ = scene_to_model(s.to_simulation_scene()[0], timestep, cast_shadows=False, fast_sim=False)
        o = m.opt
        return dict(timestep=o.timestep, integrator=mujoco.mjtIntegrator(o.integrator).name, solver=mujoco.mjtSolver(o.solver).name,
                    iterations=int(o.iterations), tolerance=o.tolerance, cone=mujoco.mjtCone(o.cone).name,
                    nbody=m.nbody, ngeom=m.ngeom, njnt=m.njnt, nu=m.nu, nv=m.nv)
    except Exception as e:  # noqa: BLE001 - informational only
        return dict(error=repr(e))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=16)
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--seconds", type=int, default=30)
    p.add_argument("--modules", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    a = p.parse_args()

    rng = np.random.default_rng(a.seed)
    t0 = time.perf_counter()
    robots = [random_robot(rng, a.modules) for _ in range(a.n)]
    build_s = time.perf_counter() - t0
    params = make_standard_batch_parameters(simulation_time=a.seconds)
    simulator = LocalSimulator(headless=True, num_simulators=a.processes)

    def scene(robot):
        s = ModularRobotScene(terrain=terrains.flat())
        s.add_robot(robot)
        return s

    # Warm-up (not timed): one short scene, so first-call costs (lazy imports, caches) are out.
    simulate_scenes(simulator, make_standard_batch_parameters(simulation_time=1), [scene(robots[0][0])])

    scenes = [scene(r) for r, _ in robots]
    t0 = time.perf_counter()
    states = simulate_scenes(simulator, params, scenes)
    wall = time.perf_counter() - t0

    disp = []
    for (robot, _), st in zip(robots, states):
        a0 = st[0].get_modular_robot_simulation_state(robot)
        a1 = st[-1].get_modular_robot_simulation_state(robot)
        disp.append(float(xy_displacement(a0, a1)))
    out = dict(
        system="revolve2",
        n=a.n,
        processes=a.processes,
        simulated_seconds=a.seconds,
        wall_s=wall,
        evals_per_s=a.n / wall,
        s_per_eval_per_process=wall * a.processes / a.n,
        body_build_s=build_s,
        modules=[m for _, m in robots],
        hinges=[len(r.body.find_modules_of_type(ActiveHinge)) for r, _ in robots],
        xy_displacement=disp,
        batch_parameters=dict(
            simulation_time=params.simulation_time,
            sampling_frequency=params.sampling_frequency,
            simulation_timestep=params.simulation_timestep,
            control_frequency=params.control_frequency,
        ),
        model_first_body=model_summary(robots[0][0], params.simulation_timestep),
        revolve2_version=version("revolve2-modular-robot-simulation"),
        mujoco_version=mujoco.__version__,
        python=platform.python_version(),
        seed=a.seed,
    )
    with open(a.out, "w") as f:
        json.dump(out, f, indent=1)
    print(f"revolve2: {a.n} evals / {wall:.2f} s = {a.n / wall:.3f} evals/s "
          f"({wall * a.processes / a.n:.2f} s/eval/process), mean xy displacement {np.mean(disp):.3f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
