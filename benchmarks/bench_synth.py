"""Speed of the simulator: frames/s of ``synthesize`` and the cost of each rendering step.

    python benchmarks/bench_synth.py                      # 1 scene x 20 s at 640 x 360
    python benchmarks/bench_synth.py --sessions 2-8 --scenes-per-session 2 --seconds 30  # demo size

The first part times the whole job (world, trajectory, rendering, sonar, JPEG, writing the
MCAP and the truth) through ``synthesize``; the second times one camera frame's steps on one
scene (cast and shade the samples, find the pixels whose samples disagree, interpolate, cast
and shade those, marine snow, exposure/noise, JPEG; see ``render.Renderer.radiance``) and one
sonar ping. Numba kernels are compiled (or loaded from the cache) before timing.

Every figure is given as CPU time (user + sys of all threads of this process, and of the
worker processes for ``--workers``) next to wall time: on a shared machine the wall time
follows the other load, and threads that wait or fight each other show up as CPU time.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from uscenes_tools.config import load_pipeline
from uscenes_tools.sessions import parse_sessions
from uscenes_tools.sim import sonar
from uscenes_tools.sim.camera import PinholeCamera
from uscenes_tools.sim.caster import MeshCaster, rotate
from uscenes_tools.sim.layout import plan_layout
from uscenes_tools.sim.noise import make_lattice
from uscenes_tools.sim.params import SynthParams
from uscenes_tools.sim.render import SCATTER_SAMPLES, Renderer, _expose, _shade
from uscenes_tools.sim.scene import SceneSpec, scene_rngs
from uscenes_tools.sim.synth import synthesize_report
from uscenes_tools.sim.trajectory import follow_terrain, plan_path
from uscenes_tools.sim.water import conditions_for
from uscenes_tools.sim.world import build_world, draw_seabed


def bench_job(params: SynthParams, workers: int) -> None:
    warm = SynthParams(**{**params.to_dict(), "sessions": (params.sessions[0],),
                          "scenes_per_session": 1, "seconds": 0.5, "rig": params.rig})
    with tempfile.TemporaryDirectory() as tmp:
        synthesize_report(Path(tmp) / "warm", warm, progress=False)  # compile / load kernels
        cpu = _cpu_seconds()
        report = synthesize_report(Path(tmp) / "run", params, progress=False, workers=workers)
        cpu = _cpu_seconds() - cpu
        size = sum(p.stat().st_size for p in (Path(tmp) / "run").rglob("*") if p.is_file())
    scenes = report.simulated
    print(f"synthesize: {scenes} scenes, {report.frames} RGB frames at {params.width}x"
          f"{params.height} in {report.seconds:.1f} s = {report.frames_per_second:.1f} frames/s "
          f"({size / 1e6:.0f} MB written, workers={workers})")
    print(f"  CPU {cpu:.1f} s = {1e3 * cpu / max(report.frames, 1):.1f} ms per RGB frame "
          "(all processes; worker start-up included)")


def _cpu_seconds() -> float:
    """user + sys of this process and of its finished children (the pool's workers)."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        usage = resource.getrusage(who)
        total += usage.ru_utime + usage.ru_stime
    return total


def bench_steps(params: SynthParams, repeat: int) -> None:
    spec = SceneSpec(params.sessions[0], 0)
    rngs = scene_rngs(params.seed, spec)
    conditions = conditions_for(spec.session)
    plan = plan_path(spec.trajectory_kind, rngs["layout"], params.seconds)
    layout = plan_layout(plan, rngs["layout"], params.seconds)
    world = build_world(layout, draw_seabed(rngs["world"], layout, make_lattice(rngs["world"])),
                        conditions, rngs["world"])
    caster = MeshCaster(world.vertices, world.triangles)
    trajectory = follow_terrain(plan, caster.highest_surface, rngs["trajectory"], 0)
    camera = PinholeCamera.from_rig(params.rig, params.width, params.height)
    renderer = Renderer(world, caster, camera, conditions, params.rig.T_base_optical(),
                        rngs["camera"], params.jpeg_quality)
    poses = trajectory.poses_at(np.linspace(0, params.seconds * 1e9, repeat + 1).astype(np.int64))
    renderer.render(poses[0], 0.0, 0)
    steps: dict[str, tuple[float, float]] = {}  # name -> (CPU s, wall s)

    def timed(name: str, fn, *args):
        cpu, wall = time.process_time(), time.perf_counter()
        out = fn(*args)
        before = steps.get(name, (0.0, 0.0))
        steps[name] = (before[0] + time.process_time() - cpu,
                       before[1] + time.perf_counter() - wall)
        return out

    grid = renderer.grid
    edge_share = 0.0

    def shade(origin, dirs, hits, pixels, lamps):
        out = np.empty((dirs.shape[0], 3), dtype=np.float32)
        _shade(origin, dirs, hits.t, hits.primitive_ids, hits.uv, pixels, world.triangles,
               world.vertex_normals, world.triangle_structure, world.materials, world.lattice,
               lamps.positions, lamps.axes, lamps.radiance, renderer.water, renderer.scatter,
               SCATTER_SAMPLES, renderer.footprint_angle, out)
        return out

    def upsample(samples, t):
        image = cv2.remap(samples.reshape(*grid.shape, 3), grid.map_x, grid.map_y,
                          cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        t_full = cv2.remap(t.reshape(grid.shape), grid.map_x, grid.map_y, cv2.INTER_NEAREST,
                           borderMode=cv2.BORDER_REPLICATE)
        return image, t_full

    for k, T in enumerate(poses[1:]):
        T_optical = T @ renderer.T_base_optical
        origin = T_optical[:3, 3].astype(np.float32)
        lamps = renderer._lamps(T_optical)
        dirs = timed("rotate rays", rotate, renderer.sample_rays, T_optical[:3, :3])
        hits = timed("cast samples", caster.cast, origin, dirs)
        samples = timed("shade samples", shade, origin, dirs, hits, grid.pixels, lamps)
        edges = timed("find edges", renderer.edges, hits)
        edge_share += edges.size / grid.need.size
        image, t_full = timed("upsample (remap)", upsample, samples, hits.t)
        edge_dirs = rotate(renderer.rays_optical[edges], T_optical[:3, :3])
        edge_hits = timed("cast edges", caster.cast, origin, edge_dirs)
        exact = timed("shade edges", shade, origin, edge_dirs, edge_hits, edges, lamps)
        image.reshape(-1, 3)[edges] = exact
        t_full.reshape(-1)[edges] = edge_hits.t
        timed("marine snow", renderer._marine_snow, image, t_full, T_optical, lamps, 1.0)
        out = np.empty(image.shape, dtype=np.uint8)
        timed("expose + noise", _expose, image, np.float32(conditions.exposure),
              np.float32(conditions.noise), renderer.gauss, k, renderer.gamma_lut, out)
        timed("jpeg (cv2)", renderer.encode, out)
        timed("sonar ping", sonar.simulate_ping, caster, T @ params.rig.T_base_sonar(),
              world.reflectivity, world.triangle_structure, sonar.SonarModel(), rngs["sonar"])
    print(f"samples: {grid.pixels.size / grid.need.size:.1%} of the pixels, edges cast in full: "
          f"{edge_share / repeat:.1%} (mean)")
    cpu = sum(v[0] for k, v in steps.items() if k != "sonar ping")
    wall = sum(v[1] for k, v in steps.items() if k != "sonar ping")
    print(f"one camera frame at {params.width}x{params.height} ({world.triangles.shape[0]} "
          f"triangles), mean of {repeat}: CPU {1e3 * cpu / repeat:.1f} ms, "
          f"wall {1e3 * wall / repeat:.1f} ms")
    for name, (cpu, wall) in steps.items():
        print(f"  {name:20s} CPU {1e3 * cpu / repeat:7.2f} ms   wall {1e3 * wall / repeat:7.2f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", default="4")
    parser.add_argument("--scenes-per-session", type=int, default=1)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=360)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=30, help="frames for the step timing")
    args = parser.parse_args()
    params = SynthParams(sessions=parse_sessions(args.sessions),
                         scenes_per_session=args.scenes_per_session, seconds=args.seconds,
                         width=args.width, height=args.height)
    load_pipeline(params.pipeline)
    bench_steps(params, args.repeat)
    bench_job(params, args.workers)


if __name__ == "__main__":
    main()
