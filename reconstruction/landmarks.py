"""Per-frame face landmarks with MediaPipe face mesh (0.10.21, 478 points with iris).

The mesh runs in tracking mode (``static_image_mode=False``): the face detector runs only when
tracking is lost, so a frame costs ~3.6 ms at 360x288 here (one face); with the default mirror
averaging (:class:`FaceLandmarker` ``mirror``) ~5.5-6.3 ms on the 2 cores. One face track is
followed per video:

- the largest face at the start (landmark bounding-box area; of faces within 10 % of the
  largest, the most central), then, frame by frame, the face nearest to the previous position
  (landmark centroid);
- a short-range face detector is also run on the first frame and every ``check_every`` frames
  (~1.5 ms each) to count faces. Only when it sees two or more faces does tracking switch to a
  mesh that follows up to ``max_faces`` faces at once (~2x the cost per frame), so that the
  nearest face can be picked. ``n_faces_max`` and a warning (naming where the tracked face
  was at the start) report it;
- faces too small for the mesh's own detector (narrower than about 1/10 of the frame's longer
  side: e.g. two people side by side in a wide frame): while no face has been tracked, a frame
  where the mesh finds none is searched by MediaPipe's full-range face detector (on the first
  such frame, then every ``check_every``-th; ~4 ms each), and the mesh then runs on a square
  view of 3x the chosen face's size around it (:meth:`FaceLandmarker.set_view`), which
  follows the face; its landmarks are those of the same pixels, in the frame's coordinates.
  A face lost from the view is searched for again. A video whose faces the mesh finds on its
  own never runs the search (no cost), and a warning says when it was used.

Output coordinates: x, y in image pixels (MediaPipe's normalised x * width, y * height; 0 at
the top-left image corner), z in the same pixel scale (MediaPipe z * width; smaller = nearer
the camera, origin near the head centre).

Decisions (measured on scikit-image's astronaut, see ``tests/test_landmarks.py``):
- frames without the face: gaps up to ``interp_gap_s`` (0.5 s) are filled by linear
  interpolation in time (held constant at the video's start/end) and marked ``valid = False``;
- longer gaps ("a face that disappears for seconds") are filled the same way so the arrays stay
  finite, marked ``valid = False``, listed in ``gaps`` and reported in ``warnings``; pass
  ``fail_gap_s`` to refuse them instead;
- fewer than 50 % of frames with the face: ``InputError('a face was found in only N % of
  frames (< 50 %)')``; no face at all: ``InputError('no face found ...')``;
- very small faces: the mesh's detector works on a 128x128 view of the whole frame, so faces
  narrower than about 1/10 of the frame's longer side are missed by it (40 px face on a
  360x288 frame: found; on 640x480: not) and found by the full-range search above; faces
  narrower than about 35 px are missed by both (``no face found (faces narrower than about
  35 px are missed)``); a face the detector sees but the mesh cannot place landmarks on is
  named as such (``no face landmarks found: a face detector saw N face(s) ...``);
- a face rotated 90 deg (or 180 deg) in the image plane is detected and tracked by MediaPipe
  itself (its detector estimates the roll from the eyes); landmarks stay in the frame's own
  pixel coordinates, so the fitting sees a rolled head pose.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import sys
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stylespeaker.common.errors import InputError

from .video import VideoReader

__all__ = ["N_LANDMARKS", "FaceLandmarker", "LandmarkTrack", "detect_landmarks",
           "track_landmarks"]

#: 468 face-mesh points + 10 iris points (refine_landmarks=True).
N_LANDMARKS = 478

# A serialized NormalizedLandmarkList of face mesh output is 478 repeated sub-messages of
# exactly 17 bytes: tag 0x0a, length 15, then x, y, z as fixed32 fields (tags 0x0d, 0x15, 0x1d).
# Reading that buffer with numpy is ~25x faster than a Python loop over the 478 protos; the
# layout is verified on every call and the slow path used if it ever differs.
_LM_DTYPE = np.dtype([("tag", "u1"), ("len", "u1"), ("tx", "u1"), ("x", "<f4"),
                      ("ty", "u1"), ("y", "<f4"), ("tz", "u1"), ("z", "<f4")])
_LM_LAYOUT = (0x0A, 15, 0x0D, 0x15, 0x1D)


def _normalized_xyz(landmark_list: Any) -> np.ndarray:
    """float32 (N, 3) normalised x, y, z of a mediapipe NormalizedLandmarkList."""
    buf = landmark_list.SerializeToString()
    if len(buf) % _LM_DTYPE.itemsize == 0:
        rec = np.frombuffer(buf, dtype=_LM_DTYPE)
        if (np.all(rec["tag"] == _LM_LAYOUT[0]) and np.all(rec["len"] == _LM_LAYOUT[1])
                and np.all(rec["tx"] == _LM_LAYOUT[2]) and np.all(rec["ty"] == _LM_LAYOUT[3])
                and np.all(rec["tz"] == _LM_LAYOUT[4])):
            out = np.empty((rec.shape[0], 3), np.float32)
            out[:, 0], out[:, 1], out[:, 2] = rec["x"], rec["y"], rec["z"]
            return out
    return np.array([(p.x, p.y, p.z) for p in landmark_list.landmark], dtype=np.float32)


@functools.lru_cache(maxsize=1)
def mirror_permutation() -> np.ndarray:
    """(478,) int64: ``perm[i]`` is the face-mesh landmark that is landmark *i*'s left/right
    mirror partner (an involution; the iris centres 468 and 473 swap).

    Computed from the shipped face-mesh landmarks of one frontal face by
    :func:`~.face_geometry.mirror_correspondence` (reflect, align, optimal assignment).
    """
    from . import face_geometry as G
    from . import face_rig as R

    lm = R.load_base()["landmarks"].astype(np.float64) * np.array([1.0, -1.0, -1.0])
    perm, _ = G.mirror_correspondence(lm)
    return np.asarray(perm, dtype=np.int64)


def _unmirror(face: np.ndarray, width: int) -> np.ndarray:
    """Landmarks found on the horizontally flipped frame → the original frame's pixels and
    landmark order (x' = W − x: pixel j of the flip is pixel W−1−j of the frame)."""
    out = face[mirror_permutation()].copy()
    out[:, 0] = width - out[:, 0]
    return out


def _mirror_average(face: np.ndarray, mirrored: list[np.ndarray]) -> np.ndarray:
    """The mean of ``face`` and the mirrored pass's landmarks of the same face (the one whose
    centroid is nearest, if within a tenth of the face's size); ``face`` alone otherwise."""
    if not mirrored:
        return face
    c, size = _centre_size(face)
    d = [float(np.linalg.norm(_centre_size(m)[0] - c)) for m in mirrored]
    k = int(np.argmin(d))
    if d[k] > 0.1 * size:
        return face
    return 0.5 * (face + mirrored[k])


@contextlib.contextmanager
def _quiet_native_stderr(enabled: bool = True) -> Iterator[None]:
    """Silence C-level writes to fd 2 (TFLite/absl start-up lines) while MediaPipe loads.

    Those lines would break the CLI's one-line error contract; Python-level stderr is restored
    untouched afterwards.
    """
    if not enabled:
        yield
        return
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable fd 2 (embedded interpreters)
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def _settle(graph: Any) -> None:
    """Wait until a (re)started graph's worker threads are idle.

    MediaPipe opens its calculators on worker threads after ``start_run`` and logs from there;
    waiting keeps those lines inside the silenced window. ``_graph`` is the solution's private
    CalculatorGraph (mediapipe 0.10.21 is pinned); without it this is a no-op.
    """
    inner = getattr(graph, "_graph", None)
    if inner is not None and hasattr(inner, "wait_until_idle"):
        inner.wait_until_idle()


class FaceLandmarker:
    """MediaPipe face mesh (tracking mode) plus a face counter; a reusable context manager.

    :meth:`locate` (MediaPipe's full-range face detector) and :meth:`set_view` (the mesh on
    a part of the frame) serve faces too small for the mesh's own detector.

    Args:
        max_faces: faces the multi-face mesh follows once several faces are seen (>= 2).
        min_detection_confidence, min_tracking_confidence: MediaPipe's thresholds.
        check_every: run the face counter every this many frames (and on the first).
        quiet: hide MediaPipe's native start-up log lines on stderr.
        mirror: also run the mesh on the horizontally mirrored frame (its own tracking graph,
            on a worker thread) and return the mean of the two results, mapped back
            (x' = W − x, partners swapped by :func:`mirror_permutation`). MediaPipe's lip
            landmarks have a left/right-asymmetric, pose-dependent bias that the mean partly
            cancels (closed loop: lip landmark error 53 → 48 %, fitted gap r 0.941 → 0.958);
            a face the mirror pass misses keeps the single-pass landmarks.
        static: still images, not a video (MediaPipe's IMAGE mode, ``static_image_mode``):
            every frame is detected afresh and faces are counted on every frame, so a
            frame's landmarks never depend on the frames before it. In tracking mode the
            same image processed twice gives landmarks ~3 px apart (the second pass starts
            from the first one's face box); the retargeting search renders unrelated views
            and needs the same answer for the same render.

    Call :meth:`reset` between videos (``track_landmarks`` does) so that tracking state never
    crosses from one video into the next. Close it (or use ``with``) to free the graphs.
    """

    def __init__(self, max_faces: int = 2, min_detection_confidence: float = 0.5,
                 min_tracking_confidence: float = 0.5, check_every: int = 10,
                 quiet: bool = True, mirror: bool = True, static: bool = False) -> None:
        if max_faces < 2:
            raise ValueError(f"max_faces must be >= 2, got {max_faces}")
        import mediapipe as mp  # lazy: heavy import, only needed when landmarks are wanted

        self.quiet = quiet
        self._fm = mp.solutions.face_mesh
        self._fd = mp.solutions.face_detection
        self.max_faces = max_faces
        self.static = bool(static)
        self.check_every = 1 if self.static else max(1, int(check_every))
        self._conf = (min_detection_confidence, min_tracking_confidence)
        self._multi: Any = None
        self.mirror = bool(mirror)
        # The mirrored pass: its own tracking graphs (their ROI state follows the flipped
        # video) and one worker thread, so that it runs while the main graph does (MediaPipe
        # computes outside the GIL).
        self._single_m: Any = None
        self._multi_m: Any = None
        self._pool: ThreadPoolExecutor | None = None
        with _quiet_native_stderr(quiet):
            self._single = self._make_mesh(1)
            if self.mirror:
                self._single_m = self._make_mesh(1)
                self._pool = ThreadPoolExecutor(max_workers=1,
                                                thread_name_prefix="mirror-landmarks")
            self._counter = self._fd.FaceDetection(
                model_selection=0, min_detection_confidence=min_detection_confidence)
            _settle(self._counter)
        self._multi_mode = False
        self._frame = 0
        # MediaPipe's full-range face detector (faces too small for the mesh's own detector),
        # made on first use; and the part of the frame the mesh runs on (None: all of it).
        self._finder: Any = None
        self._view: tuple[int, int, int, int] | None = None
        self._found = False  # did a mesh find a face on the last frame (it is tracking)?
        # graphs whose native start-up lines (printed on their first busy frame) may still come
        self._noisy: set[int] = {id(g) for g in (self._single, self._single_m, self._counter)
                                 if g is not None}

    def _run(self, graph: Any, frame: np.ndarray) -> Any:
        """graph.process(frame), silenced until the graph has produced one result."""
        if id(graph) not in self._noisy:
            return graph.process(frame)
        with _quiet_native_stderr(self.quiet):
            res = graph.process(frame)
        if getattr(res, "multi_face_landmarks", None) or getattr(res, "detections", None):
            self._noisy.discard(id(graph))
        return res

    def _make_mesh(self, n: int) -> Any:
        mesh = self._fm.FaceMesh(static_image_mode=self.static, max_num_faces=n,
                                 refine_landmarks=True,
                                 min_detection_confidence=self._conf[0],
                                 min_tracking_confidence=self._conf[1])
        _settle(mesh)
        return mesh

    def __enter__(self) -> FaceLandmarker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _graphs(self) -> tuple[Any, ...]:
        return (self._single, self._multi, self._single_m, self._multi_m, self._counter,
                self._finder)

    def close(self) -> None:
        """Free the MediaPipe graphs and the mirror thread (idempotent)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        for g in self._graphs():
            if g is not None:
                g.close()
        self._single = self._multi = self._counter = self._finder = None
        self._single_m = self._multi_m = None

    def reset(self) -> None:
        """Forget the tracking state (start of a new video)."""
        if self._single is None:
            raise RuntimeError("FaceLandmarker is closed")
        self._restart(self._graphs())
        self._multi_mode = False
        self._frame = 0
        self._view = None
        self._found = False

    def _restart(self, graphs: Iterable[Any]) -> None:
        """Reset graphs' tracking state (silenced: their models load, and log, again)."""
        with _quiet_native_stderr(self.quiet):
            for g in graphs:
                if g is not None:
                    g.reset()
                    _settle(g)
                    self._noisy.add(id(g))  # models load (and log) again on first use

    def process(self, frame: np.ndarray) -> tuple[list[np.ndarray], int]:
        """Landmarks of the faces in one frame of a video (frames must come in order).

        Args:
            frame: RGB uint8 (H, W, 3), C-contiguous.

        Returns:
            faces: one float32 (478, 3) array per face: x, y in the frame's pixels,
                z * width (of the :attr:`view`, when one is set).
            n_counted: faces the counter saw on this frame (in the view; -1 when it did not
                run).
        """
        if self._single is None:
            raise RuntimeError("FaceLandmarker is closed")
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"expected an RGB uint8 (H, W, 3) frame, got {frame.dtype} "
                             f"{frame.shape}")
        if self._view is None:
            return self._process(frame)
        x0, y0, x1, y1 = self._view
        faces, n_counted = self._process(frame[y0:y1, x0:x1])
        offset = np.array([x0, y0, 0], np.float32)
        return [f + offset for f in faces], n_counted

    @property
    def view(self) -> tuple[int, int, int, int] | None:
        """The part of each frame the mesh runs on: (x0, y0, x1, y1) pixels, or None for the
        whole frame (the default; :meth:`reset` returns to it)."""
        return self._view

    def set_view(self, view: tuple[int, int, int, int] | None, *,
                 keep_tracking: bool = False) -> None:
        """Run the mesh on ``frame[y0:y1, x0:x1]`` from the next :meth:`process` on.

        For a face too small for the mesh's own detector on the whole frame (see
        :meth:`locate`); the landmarks stay in the whole frame's pixels. A face the meshes
        were tracking is forgotten (its state would not carry over to another view), unless
        ``keep_tracking``: for a view moved by a small fraction of the face's size, which
        the tracking absorbs like head motion.
        """
        if self._found and not keep_tracking:
            self._restart((self._single, self._multi, self._single_m, self._multi_m))
            self._found = False
        if view is None:
            self._view = None
            return
        x0, y0, x1, y1 = (int(v) for v in view)
        self._view = (x0, y0, x1, y1)

    def locate(self, frame: np.ndarray) -> list[tuple[float, float, float, float]]:
        """Faces seen by MediaPipe's full-range face detector, searched over the whole frame.

        The mesh's own detector (short range, a 128x128 view of the frame) misses faces
        narrower than about 1/10 of the frame's longer side. This one (192x192) finds faces
        down to about 1/16 of the square it looks at: first the whole frame (~4 ms), then,
        if it sees none and smaller faces could be there, squares of the frame's shorter side
        overlapping by half, halved until faces of about 35 px are within reach (1920x1080:
        3, then 21 squares). Nothing is tracked: use it when the mesh finds no face.

        Args:
            frame: RGB uint8 (H, W, 3).

        Returns:
            (x0, y0, x1, y1) pixel box per face, clipped to the frame; one box per face (the
            surest where windows or detections overlap).
        """
        if self._counter is None:
            raise RuntimeError("FaceLandmarker is closed")
        if self._finder is None:
            with _quiet_native_stderr(self.quiet):
                self._finder = self._fd.FaceDetection(
                    model_selection=1, min_detection_confidence=self._conf[0])
                _settle(self._finder)
            self._noisy.add(id(self._finder))
        h, w = frame.shape[:2]
        for level in _search_windows(w, h):
            found: list[tuple[float, tuple[float, float, float, float]]] = []
            for x0, y0, side in level:
                window = frame if side == 0 else frame[y0:y0 + side, x0:x0 + side]
                found += self._detect(window, x0, y0)
            boxes = _distinct(found)
            if boxes:
                return boxes
        return []

    def _detect(self, window: np.ndarray, x0: int,
                y0: int) -> list[tuple[float, tuple[float, float, float, float]]]:
        """(score, box in frame pixels) of each face the full-range detector sees in a window
        whose top-left corner is at frame pixel (x0, y0)."""
        h, w = window.shape[:2]
        out = []
        for det in self._run(self._finder, np.ascontiguousarray(window)).detections or ():
            bb = det.location_data.relative_bounding_box
            bx0, by0 = max(0.0, bb.xmin * w), max(0.0, bb.ymin * h)
            bx1 = min(float(w), (bb.xmin + bb.width) * w)
            by1 = min(float(h), (bb.ymin + bb.height) * h)
            if bx1 > bx0 and by1 > by0:
                out.append((float(det.score[0]) if det.score else 0.0,
                            (x0 + bx0, y0 + by0, x0 + bx1, y0 + by1)))
        return out

    def _process(self, frame: np.ndarray) -> tuple[list[np.ndarray], int]:
        """:meth:`process` on the frame (or view) as given."""
        frame = np.ascontiguousarray(frame)  # no copy for decoder output
        h, w = frame.shape[:2]
        n_counted = -1
        if self.static:
            self._multi_mode = False  # decided per image: nothing carries over
        if not self._multi_mode and self._frame % self.check_every == 0:
            det = self._run(self._counter, frame).detections
            n_counted = len(det) if det else 0
            if n_counted >= 2:
                # Several faces: from now on follow all of them (up to max_faces) so the caller
                # can keep the one nearest its track. Kept for the rest of the video.
                if self._multi is None:
                    with _quiet_native_stderr(self.quiet):
                        self._multi = self._make_mesh(self.max_faces)
                        if self.mirror:
                            self._multi_m = self._make_mesh(self.max_faces)
                    self._noisy.update(id(g) for g in (self._multi, self._multi_m)
                                       if g is not None)
                self._multi_mode = True
        self._frame += 1
        mesh = self._multi if self._multi_mode else self._single
        if self._pool is None:
            faces = self._faces(mesh, frame, w, h)
            self._found = bool(faces)
            return faces, n_counted
        mesh_m = self._multi_m if self._multi_mode else self._single_m
        flipped = np.ascontiguousarray(frame[:, ::-1])
        if id(mesh) in self._noisy or id(mesh_m) in self._noisy:
            # silencing fd 2 is process-wide: never from two threads at once
            faces = self._faces(mesh, frame, w, h)
            found_m = self._faces(mesh_m, flipped, w, h)
        else:
            pending = self._pool.submit(self._faces, mesh_m, flipped, w, h)
            faces = self._faces(mesh, frame, w, h)
            found_m = pending.result()
        self._found = bool(faces) or bool(found_m)
        mirrored = [_unmirror(f, w) for f in found_m]
        return [_mirror_average(f, mirrored) for f in faces], n_counted

    def _faces(self, mesh: Any, frame: np.ndarray, w: int, h: int) -> list[np.ndarray]:
        res = self._run(mesh, frame).multi_face_landmarks
        faces: list[np.ndarray] = []
        scale = np.array([w, h, w], np.float32)
        for lm in res or ():
            xyz = _normalized_xyz(lm)
            if xyz.shape[0] == N_LANDMARKS:
                faces.append(xyz * scale)
        return faces


@dataclass
class LandmarkTrack:
    """One face's landmarks over a video.

    Attributes:
        landmarks: float32 (T, 478, 3): x, y in image pixels, z in the same pixel scale
            (MediaPipe z * image width). Finite everywhere: frames without the face are
            interpolated (see ``valid``).
        valid: bool (T,): True where the face was detected in that frame.
        times: float64 (T,): frame times in seconds from the container (first frame = 0).
        image_size: (width, height) in pixels.
        detection_rate: fraction of frames where the face was detected, in [0, 1].
        gaps: (start_s, end_s) per run of frames without the face; start = time of its first
            frame, end = time of the next detected frame (or the video's end + one frame).
        n_faces_max: most faces seen in one frame (counter, mesh or full-range detector).
        warnings: human-readable notes (several faces, a face found only by the full-range
            detector, long gaps, re-acquisition).
        interp_gap_s: gaps up to this long count as interpolated, longer ones as long gaps.
        source: the video path, if known.
    """

    landmarks: np.ndarray
    valid: np.ndarray
    times: np.ndarray
    image_size: tuple[int, int]
    detection_rate: float
    gaps: list[tuple[float, float]] = field(default_factory=list)
    n_faces_max: int = 1
    warnings: list[str] = field(default_factory=list)
    interp_gap_s: float = 0.5
    source: str = ""

    @property
    def long_gaps(self) -> list[tuple[float, float]]:
        """Gaps longer than ``interp_gap_s`` (their frames are filled but unreliable)."""
        return [g for g in self.gaps if g[1] - g[0] > self.interp_gap_s + 1e-9]


def _centre_size(face: np.ndarray) -> tuple[np.ndarray, float]:
    """Centroid (2,) and sqrt of the bounding-box area (pixels) of a (478, 3) face."""
    xy = face[:, :2]
    lo, hi = xy.min(0), xy.max(0)
    return (lo + hi) * 0.5, float(np.sqrt(max((hi - lo).prod(), 1e-6)))


def _iou(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """Intersection over union of two (x0, y0, x1, y1) boxes."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _distinct(found: list[tuple[float, tuple[float, float, float, float]]]
              ) -> list[tuple[float, float, float, float]]:
    """One box per face from (score, box) detections: a box that overlaps a surer one (IoU
    >= 0.3, or its centre inside it: the same face seen twice, or cut by a window's edge) is
    dropped."""
    def inside(p: tuple[float, float], b: tuple[float, float, float, float]) -> bool:
        return b[0] <= p[0] <= b[2] and b[1] <= p[1] <= b[3]

    boxes: list[tuple[float, float, float, float]] = []
    for _, box in sorted(found, key=lambda sb: -sb[0]):
        c = (0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3]))
        if all(_iou(box, o) < 0.3 and not inside(c, o)
               and not inside((0.5 * (o[0] + o[2]), 0.5 * (o[1] + o[3])), box) for o in boxes):
            boxes.append(box)
    return boxes


#: The full-range detector finds faces down to about this fraction of the square it looks at
#: (measured: 40 px faces on a 640x480 frame, 8 of 8 places; 35 px, 3 of 8).
_DETECT_REACH = 1 / 16
#: Faces narrower than this (pixels) are missed even by the search of
#: :meth:`FaceLandmarker.locate` (measured with the astronaut at 8 random places on 640x480,
#: 1280x720 and 1920x1080 frames: 35 px found at all 24, 30 px at 23, 25 px at 18).
_MIN_FACE_PX = 35


def _search_windows(width: int, height: int) -> list[list[tuple[int, int, int]]]:
    """Levels of windows (x0, y0, side) for :meth:`FaceLandmarker.locate`: the whole frame
    (side 0), then squares of the shorter side overlapping by half (any face under half a
    square lies whole in one), halved per level while the level before could miss faces of
    ``_MIN_FACE_PX``."""
    def starts(n: int, side: int) -> list[int]:
        xs = list(range(0, n - side + 1, side // 2))
        return xs if xs[-1] == n - side else [*xs, n - side]

    levels = [[(0, 0, 0)]]
    reach = max(width, height) * _DETECT_REACH  # smallest face the last level finds (px)
    side = min(width, height) if width != height else width // 2
    while reach > _MIN_FACE_PX and side >= 64:
        levels.append([(x, y, side) for y in starts(height, side) for x in starts(width, side)])
        reach = side * _DETECT_REACH
        side //= 2
    return levels


def _find_gaps(found: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) frame index ranges where ``found`` is False."""
    miss = (~found).astype(np.int8)
    edges = np.diff(np.concatenate([[0], miss, [0]]))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    return list(zip(starts.tolist(), stops.tolist(), strict=True))


def _fill(lm: np.ndarray, found: np.ndarray, times: np.ndarray) -> None:
    """Linear interpolation in time of the frames where ``found`` is False (in place)."""
    miss = np.flatnonzero(~found)
    if miss.size == 0:
        return
    ok = np.flatnonzero(found)
    nxt = np.searchsorted(ok, miss)  # index into ok of the next found frame
    prv = np.clip(nxt - 1, 0, ok.size - 1)
    nxt = np.clip(nxt, 0, ok.size - 1)
    i0, i1 = ok[prv], ok[nxt]
    span = times[i1] - times[i0]
    w = np.where(span > 0, (times[miss] - times[i0]) / np.where(span > 0, span, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0).astype(np.float32)[:, None, None]  # edges: hold the nearest
    lm[miss] = (1.0 - w) * lm[i0] + w * lm[i1]


#: Faces within this fraction of the largest one's size count as equally large at the start
#: of a track (identical faces side by side); the most central of them is taken.
_SIZE_TIE = 0.1
#: The view around a face found by the full-range detector, in units of its box's side.
_VIEW_FACTOR = 3.0
#: A view follows its face once the face is this fraction of its size off the view's centre.
_FOLLOW_STEP = 0.1


def _start_order(centres: list[np.ndarray], sizes: list[float],
                 frame_size: tuple[int, int]) -> list[int]:
    """Indices of the faces in the order a track prefers to start on them: the largest, and
    among equally large ones (within ``_SIZE_TIE``) the most central; then by size."""
    mid = np.array(frame_size, np.float64) * 0.5
    big = max(sizes) * (1.0 - _SIZE_TIE)
    return sorted(range(len(sizes)), key=lambda i: (
        sizes[i] < big, -sizes[i] if sizes[i] < big else 0.0,
        float(np.linalg.norm(np.asarray(centres[i], np.float64) - mid))))


class _FaceTrack:
    """Which of a frame's faces continues the track (see the module docstring).

    The largest face starts the track (of equally large ones the most central; the face a
    :class:`_FaceSearch` chose when it set ``hint``); after that, the face nearest the last
    accepted one. Within a short loss (≤ ``interp_gap_s``) a face far from the track is
    someone else and is skipped; after a longer loss the nearest face re-acquires the track
    (with a warning).
    """

    def __init__(self, interp_gap_s: float) -> None:
        self.interp_gap_s = interp_gap_s
        self.frame_size: tuple[int, int] = (0, 0)  # (width, height), set by the caller
        self.last_c: np.ndarray | None = None  # centroid of the last accepted face
        self.last_s = 0.0  # its size
        self.last_t = -np.inf
        self.hint: np.ndarray | None = None  # where the first face is expected (pixels)
        self.start: tuple[float, np.ndarray] | None = None  # time and centroid of the first
        self.warnings: list[str] = []

    @property
    def started(self) -> bool:
        return self.last_c is not None

    def pick(self, faces: list[np.ndarray], t: float) -> np.ndarray | None:
        """The face of frame time ``t`` (s) that continues the track, or None."""
        pick: np.ndarray | None = None
        if len(faces) == 1 and self.last_c is None:
            pick = faces[0]
        elif faces:
            k = self._choose([_centre_size(f) for f in faces], t)
            if k >= 0:
                pick = faces[k]
        if pick is not None:
            self.last_c, self.last_s = _centre_size(pick)
            self.last_t = t
            if self.start is None:
                self.start = (float(t), self.last_c)
        return pick

    def _choose(self, cs: list[tuple[np.ndarray, float]], t: float) -> int:
        if self.last_c is None:  # the start of the track
            if self.hint is not None:
                return int(np.argmin([float(np.linalg.norm(c - self.hint)) for c, _ in cs]))
            return _start_order([c for c, _ in cs], [s for _, s in cs], self.frame_size)[0]
        dist = [float(np.linalg.norm(c - self.last_c)) for c, _ in cs]
        k = int(np.argmin(dist))
        # Within a short gap, a face far from the track is someone else: skip it.
        # After a longer loss the nearest face re-acquires the track.
        if dist[k] > 1.5 * self.last_s and t - self.last_t <= self.interp_gap_s:
            return -1
        if dist[k] > 1.5 * self.last_s:
            self.warnings.append(f"the track was re-acquired at {t:.2f} s, "
                                 f"{t - self.last_t:.2f} s after it was lost and far from "
                                 "there; it may be another person")
        return k


def _view_around(box: tuple[float, float, float, float], width: int,
                 height: int) -> tuple[int, int, int, int]:
    """A square of ``_VIEW_FACTOR`` x the box's longer side around it, moved (not cut) to
    lie within the frame where it fits: the face fills about a third of it, well within the
    mesh's detector's reach, with room for the head to move."""
    side = int(round(_VIEW_FACTOR * max(box[2] - box[0], box[3] - box[1])))
    cx, cy = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])

    def span(c: float, n: int) -> tuple[int, int]:
        if side >= n:
            return 0, n
        lo = int(round(min(max(c - side / 2, 0.0), n - side)))
        return lo, lo + side

    x0, x1 = span(cx, width)
    y0, y1 = span(cy, height)
    return x0, y0, x1, y1


class _FaceSearch:
    """What to do on a frame where the mesh finds no face (faces too small for its detector).

    MediaPipe's full-range face detector looks at the whole frame (on the first such frame,
    then every ``every``-th); the mesh then runs on a view around the face it found (the one
    the track would start on, or the one nearest the lost track), so its landmarks come from
    the same pixels. Only before any face was tracked, or once a view is in use (the face
    was lost from it): a video whose faces the mesh sees on its own is never touched.
    """

    def __init__(self, lmk: FaceLandmarker, every: int) -> None:
        self.lmk = lmk
        self.every = max(1, every)
        self._wait = 0  # faceless frames to skip before the next search
        self.frame_size = (0, 0)  # (width, height), set by the caller
        self.found: list[tuple[float, int, tuple[int, int, int, int]]] = []  # (t, faces, view)
        self.seen_max = 0  # most faces the detector saw in one frame
        self.unmeshed_px = 0.0  # widest detected face the mesh found no landmarks on

    def retry(self, frame: np.ndarray, t: float,
              track: _FaceTrack) -> tuple[list[np.ndarray], int]:
        """(faces, faces detected) for a frame on which the mesh found none; ([], -1) when
        the detector did not run, ([], n) when the mesh found no landmarks on its n faces."""
        if (track.started and self.lmk.view is None) or self._wait > 0:
            self._wait = max(0, self._wait - 1)
            return [], -1
        self._wait = self.every - 1  # after a search that finds nothing
        boxes = self.lmk.locate(frame)
        if not boxes:
            return [], 0
        self.seen_max = max(self.seen_max, len(boxes))
        h, w = frame.shape[:2]
        centres = [np.array([0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])]) for b in boxes]
        if track.last_c is not None:
            order = list(np.argsort([float(np.linalg.norm(c - track.last_c)) for c in centres]))
        else:
            order = _start_order(centres, [math.sqrt((b[2] - b[0]) * (b[3] - b[1]))
                                           for b in boxes], (w, h))
        before = self.lmk.view
        for k in order:
            view = _view_around(boxes[k], w, h)
            self.lmk.set_view(view)
            faces, counted = self.lmk.process(frame)
            if faces:
                self.found.append((float(t), len(boxes), view))
                self._wait = 0  # the next loss searches at once
                if not track.started:
                    track.hint = centres[k]
                return faces, max(counted, len(boxes))
        self.unmeshed_px = max(self.unmeshed_px, max(b[2] - b[0] for b in boxes))
        self.lmk.set_view(before)
        return [], len(boxes)

    def follow(self, face: np.ndarray | None) -> None:
        """Keep the view (if one is in use) centred on the tracked face.

        The view moves once the face is ``_FOLLOW_STEP`` of its size off centre, so that the
        mesh's tracking (its next region from this frame's landmarks) is off by no more than
        ordinary head motion and carries on.
        """
        view = self.lmk.view
        if view is None or face is None:
            return
        x0, y0, x1, y1 = view
        c, size = _centre_size(face)
        off = c - np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1)])
        if float(np.abs(off).max()) <= _FOLLOW_STEP * size:
            return
        w, h = self.frame_size
        dx = int(round(min(max(x0 + off[0], 0.0), w - (x1 - x0)))) - x0
        dy = int(round(min(max(y0 + off[1], 0.0), h - (y1 - y0)))) - y0
        if dx or dy:
            self.lmk.set_view((x0 + dx, y0 + dy, x1 + dx, y1 + dy), keep_tracking=True)


@dataclass
class _Scan:
    """What one pass of the landmarker over the frames saw."""

    picks: list[np.ndarray | None]  # the tracked face per frame
    times: list[float]
    size: tuple[int, int]  # (width, height)
    n_faces_max: int
    warnings: list[str]
    start: tuple[float, np.ndarray] | None  # time (s) and centroid (px) of the first face
    search: _FaceSearch


def _scan(frames: Iterable[tuple[float, np.ndarray]], lmk: FaceLandmarker,
          interp_gap_s: float) -> _Scan:
    """Run the landmarker over the frames (reset first) and follow one face."""
    lmk.reset()
    track = _FaceTrack(interp_gap_s)
    search = _FaceSearch(lmk, lmk.check_every)
    picks: list[np.ndarray | None] = []
    times: list[float] = []
    n_faces_max = 0
    size: tuple[int, int] = (0, 0)
    for t, frame in frames:
        if not times:
            size = (int(frame.shape[1]), int(frame.shape[0]))
            track.frame_size = search.frame_size = size
        faces, counted = lmk.process(frame)
        if not faces:
            faces, seen = search.retry(frame, t, track)
            counted = max(counted, seen)
        n_faces_max = max(n_faces_max, counted, len(faces))
        times.append(float(t))
        picks.append(track.pick(faces, t))
        search.follow(picks[-1])
    return _Scan(picks, times, size, n_faces_max, track.warnings, track.start, search)


def _gaps(found: np.ndarray, t_arr: np.ndarray, src: str, interp_gap_s: float,
          fail_gap_s: float | None, warnings: list[str]) -> list[tuple[float, float]]:
    """(start_s, end_s) of each run without the face; long ones warned about (appended to
    ``warnings``) or, over ``fail_gap_s``, refused."""
    T = len(found)
    dt = float(np.median(np.diff(t_arr))) if T > 1 else 0.0
    gaps: list[tuple[float, float]] = []
    for a, b in _find_gaps(found):
        end = float(t_arr[b]) if b < T else float(t_arr[-1]) + dt
        gaps.append((float(t_arr[a]), end))
        length = end - float(t_arr[a])
        if fail_gap_s is not None and length > fail_gap_s:
            raise InputError(src, f"the face is lost for {length:.2f} s "
                                  f"({t_arr[a]:.2f}-{end:.2f} s), longer than {fail_gap_s:g} s")
        if length > interp_gap_s + 1e-9:
            warnings.append(f"the face is lost for {length:.2f} s ({t_arr[a]:.2f}-{end:.2f} s); "
                            "those frames are interpolated and marked invalid")
    return gaps


def _no_face(scan: _Scan) -> str:
    """The problem named when no frame has a tracked face."""
    if scan.search.seen_max:
        return (f"no face landmarks found: a face detector saw {scan.search.seen_max} face(s) "
                f"(up to {scan.search.unmeshed_px:.0f} px wide) but MediaPipe's face mesh "
                "found no landmarks on them (too small, blurred or turned away?)")
    return f"no face found (faces narrower than about {_MIN_FACE_PX} px are missed)"


def _search_notes(scan: _Scan, lm: np.ndarray, found: np.ndarray) -> list[str]:
    """Warnings on how the face was found: in a view (small face), which of several faces."""
    notes: list[str] = []
    w, h = scan.size
    if scan.search.found:
        t, _, (x0, y0, x1, y1) = scan.search.found[0]
        width = float(np.median(np.ptp(lm[found, :, 0], axis=1)))
        again = len(scan.search.found) - 1
        notes.append(
            f"the face is small in the frame (about {width:.0f} px wide in {w}x{h}; "
            "MediaPipe's face mesh misses faces narrower than about 1/10 of the frame's longer "
            f"side): found at {t:.2f} s by its full-range face detector, landmarks taken in the "
            f"{x1 - x0}x{y1 - y0} px part of the frame around it"
            + (f" (found again {again} times after it was lost)" if again else ""))
    if scan.n_faces_max >= 2 and scan.start is not None:
        t, (cx, cy) = scan.start
        notes.insert(0, f"several faces seen (up to {scan.n_faces_max} in a frame); following "
                        "one track: the largest face at the start (of equally large ones the "
                        f"most central), centred at ({cx:.0f}, {cy:.0f}) px at {t:.2f} s, then "
                        "the nearest")
    return notes


def _assemble(scan: _Scan, src: str, interp_gap_s: float, fail_gap_s: float | None,
              min_detection_rate: float) -> LandmarkTrack:
    """The LandmarkTrack of a scan: refusals, interpolated gaps, warnings."""
    out = scan.picks
    T = len(out)
    if T == 0:
        raise InputError(src, "no video frame")
    found = np.array([f is not None for f in out], dtype=bool)
    n_found = int(found.sum())
    if n_found == 0:
        raise InputError(src, _no_face(scan))
    rate = n_found / T
    if rate < min_detection_rate:
        raise InputError(src, f"a face was found in only {int(100 * rate)} % of frames "
                              f"(< {round(100 * min_detection_rate)} %)")
    t_arr = np.asarray(scan.times, dtype=np.float64)
    lm = np.zeros((T, N_LANDMARKS, 3), np.float32)
    lm[found] = np.stack([f for f in out if f is not None])
    _fill(lm, found, t_arr)
    warnings = scan.warnings
    gaps = _gaps(found, t_arr, src, interp_gap_s, fail_gap_s, warnings)
    warnings[:0] = _search_notes(scan, lm, found)
    return LandmarkTrack(landmarks=lm, valid=found, times=t_arr, image_size=scan.size,
                         detection_rate=rate, gaps=gaps, n_faces_max=max(scan.n_faces_max, 1),
                         warnings=warnings, interp_gap_s=interp_gap_s, source=src)


def track_landmarks(frames: Iterable[tuple[float, np.ndarray]], *,
                    source: str | os.PathLike[str] = "<frames>",
                    landmarker: FaceLandmarker | None = None, max_faces: int = 2,
                    interp_gap_s: float = 0.5, fail_gap_s: float | None = None,
                    min_detection_rate: float = 0.5, mirror: bool = True) -> LandmarkTrack:
    """Follow one face through ``(time_s, frame RGB uint8 (H, W, 3))`` pairs.

    Args:
        frames: e.g. :func:`~stylespeaker.reconstruction.video.iter_frames` (streamed; frames
            are not kept).
        source: path named in errors and in the result.
        landmarker: an open :class:`FaceLandmarker` to reuse (it is reset, not closed);
            default: a new one, closed on return.
        max_faces: faces followed at once when several are seen (new landmarker only).
        interp_gap_s: gaps up to this long (s) are ordinary interpolated gaps.
        fail_gap_s: if set, a gap longer than this (s) raises InputError instead of a warning.
        min_detection_rate: below this fraction of detected frames, raise InputError.
        mirror: average each frame's landmarks with those of its mirror image (new
            landmarker only; see :class:`FaceLandmarker`).

    Raises:
        InputError: no frame, no face, too few detected frames, or a gap over ``fail_gap_s``.
    """
    own = landmarker is None
    lmk = FaceLandmarker(max_faces=max_faces, mirror=mirror) if own else landmarker
    assert lmk is not None
    try:
        scan = _scan(frames, lmk, interp_gap_s)
    finally:
        if own:
            lmk.close()
    return _assemble(scan, os.fspath(source), interp_gap_s, fail_gap_s, min_detection_rate)


def detect_landmarks(path: str | os.PathLike[str], *, max_frames: int | None = None,
                     landmarker: FaceLandmarker | None = None, max_faces: int = 2,
                     interp_gap_s: float = 0.5, fail_gap_s: float | None = None,
                     mirror: bool = True) -> LandmarkTrack:
    """Decode a video and follow one face through it (see :func:`track_landmarks`).

    Returns:
        LandmarkTrack with ``times`` from the container's timestamps; its ``warnings`` start
        with the decoder's (:attr:`~.video.VideoReader.warnings`: a file that ends early).

    Raises:
        InputError: bad video (see ``video.py``) or the face problems of track_landmarks.
    """
    with VideoReader(path, max_frames) as reader:
        track = track_landmarks(reader, source=path, landmarker=landmarker, max_faces=max_faces,
                                interp_gap_s=interp_gap_s, fail_gap_s=fail_gap_s, mirror=mirror)
    track.warnings = [*reader.warnings, *track.warnings]  # the decoder's (a file ending early)
    return track
