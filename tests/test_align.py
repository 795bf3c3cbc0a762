"""Alignment on in-memory records: pairing, pose interpolation, windows, injected faults."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uscenes_tools.align import (
    DropReason,
    PoseTrack,
    align_scene,
    check_image,
    static_transform,
)
from uscenes_tools.clocks import MS
from uscenes_tools.config import PipelineConfig, StaticTransformConfig
from uscenes_tools.geometry import invert_transform, make_transform, rpy_to_quat, transform_points
from uscenes_tools.records import CameraInfo, ImageFrame, PoseSample, SonarScan, Transform

T0 = 1_700_000_000_000_000_000
CFG = PipelineConfig()
VELOCITY = np.array([0.4, 0.1, 0.0])  # m/s, straight line: linear interpolation is exact
YAW_RATE = 0.2  # rad/s, constant: slerp is exact
_, JPEG = cv2.imencode(".jpg", np.full((36, 64, 3), 128, np.uint8))
JPEG = JPEG.tobytes()


def true_T_world_base(t_ns: int) -> np.ndarray:
    dt = (t_ns - T0) / 1e9
    return make_transform(VELOCITY * dt, Rotation.from_euler("z", YAW_RATE * dt).as_quat())


def _statics() -> list[Transform]:
    # Water Linked axes: x forward, y right, z down -> 180 deg roll; camera optical frame.
    return [Transform(0, "base_link", "sonar_link", np.array([0.3, 0.0, -0.1]), rpy_to_quat(np.pi, 0, 0)),
            Transform(0, "base_link", "camera_optical_frame", np.array([0.35, 0.0, 0.0]),
                      rpy_to_quat(-np.pi / 2, 0, -np.pi / 2))]


def _camera() -> CameraInfo:
    return CameraInfo(T0, "camera_optical_frame", 64, 36, np.array([[50.0, 0, 32], [0, 50, 18], [0, 0, 1]]),
                      np.zeros(5))


def scene(seconds: float = 6.0, image_hz: float = 10, sonar_hz: float = 10, pose_hz: float = 50,
          sonar_phase_ms: int = 30, latency_ms: int = 20):
    """Records of a clean scene, in arrival order, with synchronised clocks."""
    def stamps(hz: float, phase_ms: int = 0) -> np.ndarray:
        return T0 + phase_ms * MS + (np.arange(int(seconds * hz)) * (1e9 / hz)).astype(np.int64)

    images = [ImageFrame(int(t), int(t) + latency_ms * MS, "camera_optical_frame", "jpeg", JPEG)
              for t in stamps(image_hz)]
    scans = [SonarScan(int(t), int(t) + latency_ms * MS, "sonar_link", np.zeros((10, 3), np.float32))
             for t in stamps(sonar_hz, sonar_phase_ms)]
    poses = []
    for t in stamps(pose_hz):
        T = true_T_world_base(int(t))
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        poses.append(PoseSample(int(t), int(t) + 5 * MS, "odom", "base_link", T[:3, 3], q))
    return images, scans, poses


def _align(images, scans, poses, statics=None, camera=..., cfg=CFG):
    return align_scene(images, scans, poses, _statics() if statics is None else statics,
                       _camera() if camera is ... else camera, cfg)


def test_clean_scene_pairs_every_frame_inside_the_pose_range() -> None:
    images, scans, poses = scene()
    result = _align(images, scans, poses)
    reasons = [f.drop_reason for f in result.frames]
    last_pose = poses[-1].stamp_ns
    assert all(r is None for f, r in zip(result.frames, reasons, strict=True) if f.stamp_ns <= last_pose)
    for f in result.frames:
        if f.drop_reason is None:
            assert f.sonar_residual_ns == 30 * MS and f.pose_gap_ns in (0, 20 * MS)
            assert (f.width, f.height) == (64, 36)
    assert [f.frame_index for f in result.frames] == list(range(len(images)))


def test_window_is_half_open_nearest_first_and_capped_by_poses() -> None:
    images, scans, poses = scene()
    frame = _align(images, scans, poses).frames[30]  # t = 3.0 s, window [2.0, 4.0)
    stamps = [scans[k].stamp_ns for k in frame.scan_indices]
    assert all(frame.window_start_ns <= s < frame.window_stop_ns for s in stamps)
    assert len(stamps) == 20  # scans at 2.03 .. 3.93 s
    assert np.all(np.diff(np.abs(np.array(stamps) - frame.stamp_ns)) >= 0)
    assert frame.scan_indices[0] == frame.sonar_index
    # A scan exactly at the window's stop is outside it.
    cfg = dataclasses.replace(CFG, time=dataclasses.replace(CFG.time, window_after_ms=930))
    frame = _align(images, scans, poses, cfg=cfg).frames[30]
    assert max(scans[k].stamp_ns for k in frame.scan_indices) == T0 + 3_830 * MS


def test_T_ref_sonar_maps_a_world_point_consistently() -> None:
    """A fixed world point seen in every window scan lands on one point in the ref frame."""
    images, scans, poses = scene()
    result = _align(images, scans, poses)
    frame = result.frames[30]
    T_base_sonar = static_transform(_statics(), "base_link", "sonar_link")
    P_world = np.array([[3.0, 1.0, -2.0]])
    expected = transform_points(invert_transform(frame.T_world_ref), P_world)
    for k, T_ref_sonar in zip(frame.scan_indices, frame.T_ref_sonar, strict=True):
        T_world_sonar = true_T_world_base(scans[k].stamp_ns) @ T_base_sonar
        p_sonar = transform_points(invert_transform(T_world_sonar), P_world)
        np.testing.assert_allclose(transform_points(T_ref_sonar, p_sonar), expected, atol=1e-9)
    # REP-103 reference: z up in the world (the rig is level), x along the vehicle's heading.
    R_world_ref = frame.T_world_ref[:3, :3]
    np.testing.assert_allclose(R_world_ref[:, 2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(R_world_ref[:, 0], true_T_world_base(frame.stamp_ns)[:3, 0], atol=1e-9)


def test_pose_interpolation_exact_hits_and_no_extrapolation() -> None:
    _, _, poses = scene(seconds=1.0)
    stamps = np.array([p.stamp_ns for p in poses])
    track = PoseTrack(stamps, poses, max_gap_ns=50 * MS)
    query = np.array([stamps[0], stamps[3] + 7 * MS, stamps[-1], stamps[-1] + 1, stamps[0] - 1])
    at = track.at(query)
    assert list(at.status[:3]) == [None] * 3
    assert list(at.status[3:]) == [DropReason.POSE_OUT_OF_RANGE] * 2
    assert list(at.gap_ns[:3]) == [0, 20 * MS, 0]
    for T, t in zip(at.T_world_base[:3], query[:3], strict=True):
        np.testing.assert_allclose(T, true_T_world_base(int(t)), atol=1e-12)


def test_pose_gap_is_refused() -> None:
    images, scans, poses = scene()
    poses = [p for p in poses if not T0 + 2_000 * MS < p.stamp_ns < T0 + 2_400 * MS]
    result = _align(images, scans, poses)
    gap_frames = [f for f in result.frames if T0 + 2_000 * MS < f.stamp_ns < T0 + 2_400 * MS]
    assert gap_frames and all(f.drop_reason == DropReason.POSE_GAP for f in gap_frames)
    assert all(f.pose_gap_ns == 400 * MS for f in gap_frames)
    # Frames near the gap still align, without the scans that fall in it.
    neighbour = result.frames[25]
    assert neighbour.drop_reason is None and "window_scan_without_pose" in neighbour.flags
    assert len(neighbour.scan_indices) == 20 - 4


def test_sonar_dropout_and_injected_clock_offset() -> None:
    images, scans, poses = scene()
    # Scans lost for 1 s, and the sonar driver's clock 2.5 s behind the recorder.
    scans = [dataclasses.replace(s, stamp_ns=s.stamp_ns - 2_500 * MS) for s in scans
             if not T0 + 1_000 * MS <= s.stamp_ns < T0 + 2_000 * MS]
    result = _align(images, scans, poses)
    sonar_clock = result.clocks[1]
    assert sonar_clock.corrected and sonar_clock.offset_ns == 2_500 * MS - 30 * MS
    reasons = {f.frame_index: f.drop_reason for f in result.frames}
    # After correction the scans sit 30 ms earlier than truth (50 ms assumed latency, 20 true).
    assert all(reasons[i] == DropReason.NO_SONAR_IN_TOLERANCE for i in range(11, 19))
    assert reasons[5] is None and result.frames[5].sonar_residual_ns == 0
    # The tolerance is inclusive: 100 ms away still pairs.
    assert reasons[10] is None and result.frames[10].sonar_residual_ns == -100 * MS
    assert reasons[19] is None and result.frames[19].sonar_residual_ns == 100 * MS
    assert result.counts()["no_sonar_in_tolerance"] == 8


def test_duplicates_out_of_order_and_bad_images() -> None:
    images, scans, poses = scene()
    images = list(images)
    images.insert(11, images[10])  # the same message twice
    # Arrived out of order: the later stamp was received first.
    images[20], images[21] = (dataclasses.replace(images[20], stamp_ns=images[21].stamp_ns),
                              dataclasses.replace(images[21], stamp_ns=images[20].stamp_ns))
    images[30] = dataclasses.replace(images[30], data=JPEG[: len(JPEG) // 2])  # truncated
    images[31] = dataclasses.replace(images[31], data=b"not a jpeg at all")
    scans = [*scans, scans[5]]  # a duplicate scan is not paired twice
    result = _align(images, scans, poses)
    assert result.clocks[0].non_monotonic == 1 and result.clocks[0].duplicates == 1
    stamps = [f.stamp_ns for f in result.frames]
    assert stamps == sorted(stamps)
    reasons = [f.drop_reason for f in result.frames]
    assert reasons[11] == DropReason.DUPLICATE_FRAME and reasons[10] is None
    assert reasons[30] == reasons[31] == DropReason.UNDECODABLE_IMAGE
    assert len(result.scans) == len(scans) - 1


def test_missing_extrinsics_camera_info_and_poses() -> None:
    images, scans, poses = scene(seconds=1.0)
    result = _align(images, scans, poses, statics=_statics()[1:])
    assert {f.drop_reason for f in result.frames} == {DropReason.MISSING_EXTRINSICS}
    assert any("base_link -> sonar_link" in p for p in result.problems)
    result = _align(images, scans, poses, camera=None)
    assert {f.drop_reason for f in result.frames} == {DropReason.MISSING_CAMERA_INFO}
    result = _align(images, scans, [])
    assert {f.drop_reason for f in result.frames} == {DropReason.POSE_OUT_OF_RANGE}
    assert any("no poses on /odometry" in p for p in result.problems)


def test_definition_extrinsics_fill_in_for_missing_tf_static() -> None:
    images, scans, poses = scene(seconds=1.0)
    fallback = StaticTransformConfig(parent="base_link", child="sonar_link",
                                     translation=(0.3, 0.0, -0.1), rpy_deg=(180.0, 0.0, 0.0))
    cfg = dataclasses.replace(CFG, static_transforms=(fallback,))
    result = _align(images, scans, poses, statics=_statics()[1:], cfg=cfg)
    assert result.frames[2].drop_reason is None
    np.testing.assert_allclose(result.extrinsics.T_base_sonar,
                               static_transform(_statics(), "base_link", "sonar_link"), atol=1e-12)


def test_static_chain_through_inverted_edges() -> None:
    a_b = Transform(0, "a", "b", np.array([1.0, 0, 0]), rpy_to_quat(0, 0, np.pi / 2))
    c_b = Transform(0, "c", "b", np.array([0, 2.0, 0]), rpy_to_quat(0.3, 0, 0))
    T_a_c = static_transform([a_b, c_b], "a", "c")
    expected = make_transform(a_b.translation, a_b.rotation) @ invert_transform(
        make_transform(c_b.translation, c_b.rotation))
    np.testing.assert_allclose(T_a_c, expected, atol=1e-12)
    assert static_transform([a_b], "a", "z") is None


@pytest.mark.parametrize("encoding,data,width,height,ok", [
    ("jpeg", JPEG, 0, 0, True),
    ("jpeg", JPEG[:-2], 0, 0, False),  # no end marker
    ("jpeg", b"\xff\xd8" + bytes(50) + b"\xff\xd9", 0, 0, False),
    ("png", cv2.imencode(".png", np.zeros((5, 7), np.uint8))[1].tobytes(), 0, 0, True),
    ("png", b"\x89PNG\r\n\x1a\n" + bytes(40), 0, 0, False),
    ("rgb8", bytes(2 * 3 * 3), 3, 2, True),
    ("mono8", bytes(5), 3, 2, False),
    ("yuv422", b"", 0, 0, False),
])
def test_check_image(encoding: str, data: bytes, width: int, height: int, ok: bool) -> None:
    check = check_image(ImageFrame(0, 0, "cam", encoding, data, width, height))
    assert check.ok == ok, check.problem
    if ok and encoding == "jpeg":
        assert (check.width, check.height) == (64, 36)
    if ok and encoding == "png":
        assert (check.width, check.height) == (7, 5)
