"""CPU cost of one simulated sonar ping (``sonar.simulate_ping``) on a demo scene.

    python benchmarks/bench_sonar.py                 # session 4, scene 0, 100 pings along its path
    python benchmarks/bench_sonar.py --session 2 --pings 200

The world and trajectory are those of ``uscenes-tools synth`` for that scene (seed 0); the
pings are spread over the scene's 30 s path. Reported: CPU time (user + sys of all threads of
this process, ``time.process_time``) and wall time per ping, mean over the pings after one
warm-up ping (numba kernels compiled or loaded from the cache).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from uscenes_tools.sim import sonar
from uscenes_tools.sim.caster import MeshCaster
from uscenes_tools.sim.layout import plan_layout
from uscenes_tools.sim.noise import make_lattice
from uscenes_tools.sim.params import SynthParams
from uscenes_tools.sim.scene import SceneSpec, scene_rngs
from uscenes_tools.sim.trajectory import follow_terrain, plan_path
from uscenes_tools.sim.water import conditions_for
from uscenes_tools.sim.world import build_world, draw_seabed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--session", type=int, default=4)
    parser.add_argument("--scene", type=int, default=0)
    parser.add_argument("--pings", type=int, default=100)
    args = parser.parse_args()
    params, seconds = SynthParams(), 30.0
    spec = SceneSpec(args.session, args.scene)
    rngs = scene_rngs(params.seed, spec)
    plan = plan_path(spec.trajectory_kind, rngs["layout"], seconds)
    layout = plan_layout(plan, rngs["layout"], seconds)
    world = build_world(layout, draw_seabed(rngs["world"], layout, make_lattice(rngs["world"])),
                        conditions_for(spec.session), rngs["world"])
    caster = MeshCaster(world.vertices, world.triangles)
    trajectory = follow_terrain(plan, caster.highest_surface, rngs["trajectory"], 0)
    stamps = np.linspace(0, seconds * 1e9, args.pings + 1).astype(np.int64)
    poses = trajectory.poses_at(stamps) @ params.rig.T_base_sonar()
    model = sonar.SonarModel()

    def ping(T: np.ndarray) -> sonar.Ping:
        return sonar.simulate_ping(caster, T, world.reflectivity, world.triangle_structure,
                                   model, rngs["sonar"])

    ping(poses[0])
    cpu, wall = time.process_time(), time.perf_counter()
    valid = [int(ping(T).valid.sum()) for T in poses[1:]]
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    print(f"sonar ping, session {args.session} scene {args.scene} ({spec.trajectory_kind}, "
          f"{world.triangles.shape[0]} triangles), mean of {args.pings}: "
          f"CPU {1e3 * cpu / args.pings:.2f} ms, wall {1e3 * wall / args.pings:.2f} ms, "
          f"{np.mean(valid):.0f} returns per ping")


if __name__ == "__main__":
    main()
