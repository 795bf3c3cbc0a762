"""What the camera's interpolation changes in the data: the same frames rendered with every
pixel cast (``step 1``, the camera before the speed work of issue 13) and as shipped (every
second pixel per axis cast, the rest interpolated, disagreeing cells cast in full: ``step 2``),
compared at full size and at the model's input (JPEG, decoded, undistorted and area-resized
as ``aquabev.data`` does).

    PYTHONPATH=. python benchmarks/camera_interpolation.py [--session 4] [--scenes 2] [--frames 12]
    PYTHONPATH=. python benchmarks/camera_interpolation.py --synth RAW [--session 4]

``--synth RAW`` instead writes the demo's logs of ``--session`` rendered with every pixel cast
(one process, in ``RAW/session_NN/``), the same scenes, sonar and poses as the demo's: build
their targets and evaluate a trained checkpoint on them and on the demo's to see what the
interpolation costs a model.

Both renderers get the same generator state, so noise, marine snow and lamps are identical:
every difference is the interpolation and the texture band limit that goes with it. For scale,
the script also gives the JPEG round trip error of the shipped frames (what every stored frame
already carries) and the difference between consecutive compared frames of a scene.
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import cv2
import numpy as np

from aquabev.data import Lens, Undistorter, decode_resized
from uscenes_tools.sim import scene as scene_module
from uscenes_tools.sim.params import SynthParams
from uscenes_tools.sim.render import RENDER_STEP, Renderer
from uscenes_tools.sim.scene import SceneSpec, _build, scene_rngs
from uscenes_tools.sim.synth import synthesize_report

MODEL_INPUT = (64, 112)  # (H, W) of the tiny configs


def render_pair(spec: SceneSpec, params: SynthParams, frames: int) -> tuple[list, list, object]:
    """(step-1 frames, step-2 frames, camera) of ``frames`` evenly spaced kept frames."""
    scene = _build(spec, params, scene_rngs(params.seed, spec))
    stream = scene.timing.streams["image"]
    kept = np.flatnonzero(stream.kept)
    chosen = kept[np.linspace(0, kept.size - 1, frames).round().astype(int)]
    poses = scene.trajectory.poses_at(stream.true_ns[chosen])
    images = {}
    for step in (1, RENDER_STEP):
        renderer = Renderer(scene.world, scene.caster, scene.camera, scene.conditions,
                            params.rig.T_base_optical(), scene_rngs(params.seed, spec)["camera"],
                            params.jpeg_quality, step=step)
        images[step] = [renderer.render(pose, (int(stream.true_ns[i]) - scene.timing.start_ns) * 1e-9, int(i))
                        for pose, i in zip(poses, chosen, strict=True)]
    return images[1], images[RENDER_STEP], scene.camera


def synth_every_pixel(out, params: SynthParams) -> None:
    """The demo's logs of ``params.sessions`` with the every-pixel camera (in this process:
    the scene module's renderer is swapped here, which spawned workers would not see)."""
    scene_module.Renderer = functools.partial(Renderer, step=1)  # the camera before the speed work
    report = synthesize_report(out, params, progress=False, workers=1)
    print(f"wrote {report.frames} RGB frames rendered at every pixel: {report.manifest_path}")


def model_input(bgr: np.ndarray, camera, quality: int, undistorter: Undistorter) -> np.ndarray:
    ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    lens = Lens(camera.K, camera.D, "plumb_bob")
    return decode_resized(jpeg.tobytes(), "jpeg", camera.width, camera.height, MODEL_INPUT, lens, undistorter)


def differences(a: list[np.ndarray], b: list[np.ndarray]) -> dict[str, float]:
    d = np.abs(np.stack(a).astype(np.float64) - np.stack(b).astype(np.float64))
    mse = float(np.mean(d ** 2))
    return {"mean": float(d.mean()), "p99": float(np.percentile(d, 99)), "max": float(d.max()),
            "psnr": 10 * np.log10(255.0 ** 2 / mse) if mse > 0 else float("inf")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--session", type=int, default=4, help="simulated session (4: the test session)")
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--frames", type=int, default=12, help="frames per scene")
    parser.add_argument("--seconds", type=float, default=30.0, help="scene length (the demo's)")
    parser.add_argument("--seed", type=int, default=0, help="the demo's seed")
    parser.add_argument("--synth", type=Path, metavar="RAW", help="write the session's logs rendered at every pixel")
    args = parser.parse_args()
    params = SynthParams(sessions=(args.session,), seconds=args.seconds, seed=args.seed)
    if args.synth:
        synth_every_pixel(args.synth, params)
        return
    neighbours_a, neighbours_b = [], []
    undistorter = Undistorter()
    rows = {"full size (640 x 360, uint8)": [], f"model input ({MODEL_INPUT[1]} x {MODEL_INPUT[0]})": []}
    jpeg_rows = {k: [] for k in rows}
    for index in range(args.scenes):
        ones, twos, camera = render_pair(SceneSpec(args.session, index), params, args.frames)
        neighbours_a += twos[:-1]
        neighbours_b += twos[1:]
        for one, two in zip(ones, twos, strict=True):
            rows["full size (640 x 360, uint8)"].append((one, two))
            _, jpeg = cv2.imencode(".jpg", two, [cv2.IMWRITE_JPEG_QUALITY, params.jpeg_quality])
            jpeg_rows["full size (640 x 360, uint8)"].append((two, cv2.imdecode(jpeg, cv2.IMREAD_COLOR)))
            small = [model_input(x, camera, params.jpeg_quality, undistorter) for x in (one, two)]
            rows[f"model input ({MODEL_INPUT[1]} x {MODEL_INPUT[0]})"].append(tuple(small))
            lossless = cv2.resize(cv2.cvtColor(two, cv2.COLOR_BGR2RGB), MODEL_INPUT[::-1], interpolation=cv2.INTER_AREA)
            jpeg_rows[f"model input ({MODEL_INPUT[1]} x {MODEL_INPUT[0]})"].append(
                (cv2.resize(cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB),
                            MODEL_INPUT[::-1], interpolation=cv2.INTER_AREA), lossless))
    print(f"session {args.session}, {args.scenes} scenes x {args.frames} frames, seed {args.seed}: "
          f"|step 1 - step {RENDER_STEP}| in grey levels (0-255)\n")
    print(f"| {'compared':<58} | mean | p99 | max | PSNR (dB) |\n|---|---|---|---|---|")
    for name, pairs in rows.items():
        d = differences([p[0] for p in pairs], [p[1] for p in pairs])
        print(f"| {'interpolation, ' + name:<58} | {d['mean']:.2f} | {d['p99']:.0f} | {d['max']:.0f} | {d['psnr']:.1f} |")
    for name, pairs in jpeg_rows.items():
        d = differences([p[0] for p in pairs], [p[1] for p in pairs])
        print(f"| {'JPEG q' + str(params.jpeg_quality) + ' round trip, ' + name:<58} | {d['mean']:.2f} | "
              f"{d['p99']:.0f} | {d['max']:.0f} | {d['psnr']:.1f} |")
    d = differences(neighbours_a, neighbours_b)
    gap = args.seconds / max(args.frames - 1, 1)
    print(f"| {f'two frames {gap:.1f} s apart (step 2), full size':<58} | {d['mean']:.2f} | {d['p99']:.0f} | "
          f"{d['max']:.0f} | {d['psnr']:.1f} |")


if __name__ == "__main__":
    main()
