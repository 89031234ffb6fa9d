"""Landmarks: real clips, tracking decisions, and every bad input of the front-end issue."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import skimage.data

from stylespeaker.common.errors import InputError
from stylespeaker.reconstruction.landmarks import (
    N_LANDMARKS,
    FaceLandmarker,
    LandmarkTrack,
    _normalized_xyz,
    detect_landmarks,
    track_landmarks,
)

# astronaut's face spans about x 179-271, y 71-177 of the 512x512 photo; this crop holds it
# with margins, so the face is ~0.42 of the crop's width.
_CROP = (slice(20, 240), slice(115, 335))
_FACE_FRACTION = 92 / 220


def face(size: int) -> np.ndarray:
    """RGB uint8 (size, size, 3) crop of the astronaut photo, face ~0.42 * size wide."""
    img = np.ascontiguousarray(skimage.data.astronaut()[_CROP])
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def canvas(w: int, h: int, *parts: tuple[np.ndarray, int, int]) -> np.ndarray:
    """Grey (h, w, 3) frame with each (image, x, y) pasted at its top-left corner."""
    out = np.full((h, w, 3), 128, np.uint8)
    for img, x, y in parts:
        out[y:y + img.shape[0], x:x + img.shape[1]] = img
    return out


def write(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        out.write(np.ascontiguousarray(f[:, :, ::-1]))
    out.release()
    return path


@pytest.fixture(scope="module")
def lmk() -> Iterator[FaceLandmarker]:
    with FaceLandmarker() as landmarker:
        yield landmarker


def _plausible(track: LandmarkTrack) -> None:
    w, h = track.image_size
    lm = track.landmarks
    assert lm.dtype == np.float32 and lm.shape == (len(track.times), N_LANDMARKS, 3)
    assert np.isfinite(lm).all()
    assert (lm[..., 0] >= 0).all() and (lm[..., 0] <= w).all()
    assert (lm[..., 1] >= 0).all() and (lm[..., 1] <= h).all()
    # z in pixel scale: depth range of a face is comparable to its width, not 1000x off
    width = lm[..., 0].max(1) - lm[..., 0].min(1)
    depth = lm[..., 2].max(1) - lm[..., 2].min(1)
    assert (depth > 0.2 * width).all() and (depth < 2.0 * width).all()


def test_fast_conversion_matches_protos() -> None:
    from mediapipe.framework.formats import landmark_pb2

    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(N_LANDMARKS, 3)).astype(np.float32)
    msg = landmark_pb2.NormalizedLandmarkList()
    for x, y, z in xyz:
        msg.landmark.add(x=x, y=y, z=z)
    np.testing.assert_array_equal(_normalized_xyz(msg), xyz)
    msg.landmark[3].visibility = 0.5  # a different layout falls back to the slow path
    np.testing.assert_array_equal(_normalized_xyz(msg), xyz)


@pytest.mark.real
def test_real_clips_face_in_every_frame(real_dir: Path, lmk: FaceLandmarker) -> None:
    clips = sorted(p for p in (real_dir / "video").iterdir() if p.suffix in (".mp4", ".mpg"))
    assert len(clips) >= 8
    for clip in clips:
        track = detect_landmarks(clip, landmarker=lmk)
        assert track.detection_rate == 1.0, clip.name
        assert track.valid.all() and track.gaps == [] and track.n_faces_max == 1
        assert track.warnings == []
        _plausible(track)
        # lips (13 upper inner, 14 lower inner) lie below the eyes (33, 263) in an upright face
        lm = track.landmarks
        assert (lm[:, 14, 1] > lm[:, [33, 263], 1].max(1)).all()
    assert track.times[0] == 0.0


def test_no_face(tmp_path: Path, lmk: FaceLandmarker) -> None:
    coffee = cv2.resize(skimage.data.coffee(), (200, 150))
    path = write(tmp_path / "coffee.mp4", [coffee] * 5)
    with pytest.raises(InputError, match="no face found"):
        detect_landmarks(path, landmarker=lmk)


def test_face_disappears_for_two_seconds(tmp_path: Path, lmk: FaceLandmarker) -> None:
    f = canvas(240, 240, (face(220), 10, 10))
    blank = canvas(240, 240)
    path = write(tmp_path / "gone.mp4", [f] * 15 + [blank] * 20 + [f] * 15)  # 10 fps
    track = detect_landmarks(path, landmarker=lmk)
    assert track.detection_rate == pytest.approx(0.6)
    assert track.valid[:15].all() and not track.valid[15:35].any() and track.valid[35:].all()
    assert len(track.gaps) == 1
    assert track.gaps[0] == pytest.approx((1.5, 3.5), abs=1e-3)
    assert track.long_gaps == track.gaps
    assert any("lost for 2.00 s" in w for w in track.warnings)
    _plausible(track)  # filled frames are finite and in the image
    with pytest.raises(InputError, match="lost for 2.00 s"):
        detect_landmarks(path, landmarker=lmk, fail_gap_s=1.0)


def test_short_gap_is_interpolated(tmp_path: Path, lmk: FaceLandmarker) -> None:
    left = canvas(300, 240, (face(220), 0, 10))
    right = canvas(300, 240, (face(220), 80, 10))
    blank = canvas(300, 240)
    path = write(tmp_path / "short.mp4", [left] * 8 + [blank] * 3 + [right] * 8)
    track = detect_landmarks(path, landmarker=lmk)
    assert track.gaps == [pytest.approx((0.8, 1.1), abs=1e-3)]
    assert track.long_gaps == [] and track.warnings == []
    assert (~track.valid).sum() == 3
    # linear in time between the last frame before and the first after the gap
    lm = track.landmarks
    for k, i in enumerate(range(8, 11), start=1):
        np.testing.assert_allclose(lm[i], lm[7] + (lm[11] - lm[7]) * k / 4, atol=1e-3)


def test_too_few_face_frames(tmp_path: Path, lmk: FaceLandmarker) -> None:
    f = canvas(240, 240, (face(220), 10, 10))
    path = write(tmp_path / "rare.mp4", [f] * 5 + [canvas(240, 240)] * 15)
    with pytest.raises(InputError) as e:
        detect_landmarks(path, landmarker=lmk)
    assert e.value.problem == "a face was found in only 25 % of frames (< 50 %)"


def test_two_faces_follow_the_larger(tmp_path: Path, lmk: FaceLandmarker) -> None:
    # the smaller face is on the left, so "first detected" or "leftmost" would be wrong
    frame = canvas(480, 260, (face(150), 10, 55), (face(240), 230, 10))
    path = write(tmp_path / "two.mp4", [frame] * 8)
    track = detect_landmarks(path, landmarker=lmk)
    assert track.n_faces_max == 2 and track.detection_rate == 1.0
    assert any("several faces" in w for w in track.warnings)
    cx = track.landmarks[..., 0].mean(1)
    assert (cx > 230).all()  # every frame on the large face
    width = np.ptp(track.landmarks[..., 0], axis=1)
    assert (width > 0.3 * 240).all()


def test_second_face_appears_later(tmp_path: Path, lmk: FaceLandmarker) -> None:
    one = canvas(480, 260, (face(240), 230, 10))
    two = canvas(480, 260, (face(240), 0, 10), (face(240), 240, 10))
    path = write(tmp_path / "later.mp4", [one] * 6 + [two] * 12)
    track = detect_landmarks(path, landmarker=lmk)
    assert track.n_faces_max == 2 and track.detection_rate == 1.0
    cx = track.landmarks[..., 0].mean(1)
    assert (cx > 240).all()  # stays on the face it started with


def test_face_rotated_90_degrees(tmp_path: Path, lmk: FaceLandmarker) -> None:
    up = canvas(240, 240, (face(220), 10, 10))
    rot = np.ascontiguousarray(np.rot90(up))  # counter-clockwise
    t_up = detect_landmarks(write(tmp_path / "up.mp4", [up] * 6), landmarker=lmk)
    t_rot = detect_landmarks(write(tmp_path / "rot.mp4", [rot] * 6), landmarker=lmk)
    assert t_rot.detection_rate == 1.0
    # the same landmarks, in the rotated frame's own pixel coordinates: (x, y) -> (y, W - x)
    expect = np.stack([t_up.landmarks[..., 1], 240 - t_up.landmarks[..., 0]], -1)
    err = np.linalg.norm(t_rot.landmarks[..., :2] - expect, axis=-1)
    assert np.median(err) < 3.0


def test_small_faces(tmp_path: Path, lmk: FaceLandmarker) -> None:
    small = face(round(40 / _FACE_FRACTION))  # a face 40 px wide
    # 40 px in a 320x240 frame (1/8 of the width): the mesh finds it on its own
    ok = write(tmp_path / "small_ok.mp4", [canvas(320, 240, (small, 100, 60))] * 5)
    track = detect_landmarks(ok, landmarker=lmk)
    assert track.detection_rate == 1.0 and track.warnings == []
    assert 30 < np.ptp(track.landmarks[0, :, 0]) < 55
    # the same face in a 640x480 frame (1/16): too small for the mesh's detector, found by
    # the full-range detector and its landmarks taken in a view around it
    far = write(tmp_path / "small_far.mp4", [canvas(640, 480, (small, 300, 200))] * 5)
    track = detect_landmarks(far, landmarker=lmk)
    assert track.detection_rate == 1.0 and track.n_faces_max == 1
    assert 30 < np.ptp(track.landmarks[0, :, 0]) < 55
    centre = np.array([300, 200]) + small.shape[0] / 2
    assert np.abs(track.landmarks[..., :2].mean(1) - centre).max() < 10
    assert len(track.warnings) == 1
    assert track.warnings[0].startswith("the face is small in the frame (about 40 px wide in "
                                        "640x480;")
    assert "found at 0.00 s by its full-range face detector" in track.warnings[0]
    # 20 px: below both detectors' reach, a clear error
    tiny = write(tmp_path / "small_no.mp4",
                 [canvas(640, 480, (face(round(20 / _FACE_FRACTION)), 300, 200))] * 5)
    with pytest.raises(InputError) as e:
        detect_landmarks(tiny, landmarker=lmk)
    assert e.value.problem == "no face found (faces narrower than about 35 px are missed)"


def test_two_small_faces_side_by_side(tmp_path: Path, lmk: FaceLandmarker) -> None:
    # the whole photo twice side by side: each face (~87 px) is under 1/10 of the 960 px width,
    # so the mesh's own detector sees neither (this was "no face found")
    photo = cv2.resize(skimage.data.astronaut(), (480, 480), interpolation=cv2.INTER_AREA)
    pair = write(tmp_path / "pair.mp4", [np.hstack([photo, photo])] * 6)
    track = detect_landmarks(pair, landmarker=lmk)
    assert track.detection_rate == 1.0 and track.n_faces_max == 2
    # equally large: the more central one (the right copy: its face is nearer x = 480)
    assert (track.landmarks[..., 0].mean(1) > 480).all()
    assert track.warnings[0].startswith("several faces seen (up to 2 in a frame); following "
                                        "one track: the largest face at the start (of equally "
                                        "large ones the most central), centred at (")
    assert "the face is small in the frame" in track.warnings[1] and len(track.warnings) == 2
    assert lmk.view is not None  # the mesh ran on a part of the frame
    # the landmarks in the view are those of the face itself: the photo alone (the mesh finds
    # its face on its own; a new video starts on the whole frame) gives the same points,
    # shifted by the 480 px
    alone = detect_landmarks(write(tmp_path / "alone.mp4", [photo] * 6), landmarker=lmk)
    assert lmk.view is None and alone.warnings == []
    err = np.linalg.norm(track.landmarks[..., :2] - alone.landmarks[..., :2] - [480, 0], axis=-1)
    assert np.median(err) < 1.0


def test_detected_face_without_landmarks_is_named() -> None:
    from stylespeaker.reconstruction.landmarks import _FaceSearch, _no_face, _Scan

    search = _FaceSearch(None, 10)  # type: ignore[arg-type]  # no landmarker needed here
    search.seen_max, search.unmeshed_px = 2, 31.6
    scan = _Scan([None] * 3, [0.0, 0.1, 0.2], (640, 480), 2, [], None, search)
    assert _no_face(scan) == ("no face landmarks found: a face detector saw 2 face(s) (up to "
                              "32 px wide) but MediaPipe's face mesh found no landmarks on "
                              "them (too small, blurred or turned away?)")


def test_small_face_is_followed(tmp_path: Path, lmk: FaceLandmarker) -> None:
    small = face(round(40 / _FACE_FRACTION))
    xs = [40 + 6 * i for i in range(40)]  # 240 px across a 640x480 frame, 2x the view's width
    path = write(tmp_path / "moving.mp4", [canvas(640, 480, (small, x, 200)) for x in xs])
    track = detect_landmarks(path, landmarker=lmk)
    assert track.detection_rate == 1.0 and track.gaps == []
    cx = track.landmarks[..., 0].mean(1)
    np.testing.assert_allclose(cx - cx[0], np.array(xs) - xs[0], atol=2.0)


def test_one_frame(tmp_path: Path, lmk: FaceLandmarker) -> None:
    path = write(tmp_path / "one.mp4", [canvas(240, 240, (face(220), 10, 10))])
    track = detect_landmarks(path, landmarker=lmk)
    assert track.landmarks.shape == (1, N_LANDMARKS, 3) and track.valid.tolist() == [True]
    assert track.times.tolist() == [0.0] and track.gaps == []


def test_bad_video_errors_pass_through(tmp_path: Path, lmk: FaceLandmarker) -> None:
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(InputError, match="empty file"):
        detect_landmarks(tmp_path / "empty.mp4", landmarker=lmk)


def test_frames_api_and_lifecycle() -> None:
    f = canvas(240, 240, (face(220), 10, 10))
    with FaceLandmarker() as landmarker:
        a = track_landmarks([(i * 0.04, f) for i in range(3)], landmarker=landmarker)
        b = track_landmarks([(i * 0.04, f) for i in range(3)], landmarker=landmarker)
        np.testing.assert_allclose(a.landmarks, b.landmarks, atol=1e-3)  # reset between runs
        assert a.image_size == (240, 240)
    with pytest.raises(RuntimeError):
        landmarker.process(f)
    with pytest.raises(InputError, match="no video frame"):
        track_landmarks([], source="x.mp4")


def test_no_native_log_lines_on_stderr(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    # the CLI prints exactly one error line; MediaPipe's start-up lines must not add to it
    coffee = cv2.resize(skimage.data.coffee(), (200, 150))
    path = write(tmp_path / "coffee.mp4", [coffee] * 3)
    two = write(tmp_path / "two.mp4", [canvas(480, 260, (face(240), 0, 10),
                                              (face(240), 240, 10))] * 3)
    capfd.readouterr()
    with FaceLandmarker() as landmarker:
        detect_landmarks(two, landmarker=landmarker)
        with pytest.raises(InputError):
            detect_landmarks(path, landmarker=landmarker)
    assert capfd.readouterr().err == ""


def test_mirror_permutation() -> None:
    from stylespeaker.reconstruction.face_model import build_face_model_arrays
    from stylespeaker.reconstruction.landmarks import mirror_permutation

    perm = mirror_permutation()
    assert perm.shape == (N_LANDMARKS,)
    np.testing.assert_array_equal(perm[perm], np.arange(N_LANDMARKS))  # an involution
    np.testing.assert_array_equal(perm[:468], build_face_model_arrays().mirror)
    assert perm[468] == 473 and perm[473] == 468  # the iris centres swap
    for mid in (1, 13, 14, 152):  # nose tip, inner lip centres, chin: on the midline
        assert perm[mid] == mid


def test_mirror_pass_is_exactly_symmetric() -> None:
    # with mirror averaging, the landmarks of the flipped frame are the flipped landmarks of
    # the frame: both runs average the same two MediaPipe results (x' = W - x, partners
    # swapped); a wrong flip convention or partner map breaks this
    from stylespeaker.reconstruction.landmarks import _unmirror

    f = canvas(260, 240, (face(200), 40, 20))
    g = np.ascontiguousarray(f[:, ::-1])
    with FaceLandmarker(mirror=True) as landmarker:
        a = track_landmarks([(i * 0.04, f) for i in range(3)], landmarker=landmarker)
        b = track_landmarks([(i * 0.04, g) for i in range(3)], landmarker=landmarker)
    back = np.stack([_unmirror(x, 260) for x in b.landmarks])
    np.testing.assert_allclose(back, a.landmarks, atol=0.02)


def test_mirror_average_close_to_single_pass(real_dir: Path) -> None:
    path = real_dir / "video" / "grid_brbk7n.mpg"
    with FaceLandmarker(mirror=False) as one, FaceLandmarker(mirror=True) as both:
        assert not one.mirror and both.mirror
        a = detect_landmarks(path, landmarker=one, max_frames=20)
        b = detect_landmarks(path, landmarker=both, max_frames=20)
    _plausible(b)
    d = np.linalg.norm(a.landmarks[..., :2] - b.landmarks[..., :2], axis=-1)
    # the two passes differ by MediaPipe's left/right asymmetry: ~0.6 px on this clip
    assert 0.05 < np.median(d) < 2.0
