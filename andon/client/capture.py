"""Capture sources: cameras, side-by-side stereo devices, video files, image folders and
synthetic (callable-backed) frames, each read by its own thread that keeps only the newest
frame.

Every frame is (h, w, 3) uint8 RGB (BGR from OpenCV is converted here, once) with a
`capture_time` in seconds of `time.monotonic()` (DESIGN.md §3). A source is a context
manager: `with source:` starts its thread (and opens the device, raising if it cannot), the
end of the block stops and joins it. Errors of the device (cannot open, end of file, a failed
read, an exception from a render callable) are kept and raised to the caller by `latest()`;
nothing is swallowed. No daemon threads.

Newest wins: a reader slower than the source misses frames; each one overwritten unread is
counted in `dropped`.
"""

from __future__ import annotations

import glob
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Generic, Protocol, Self, TypeVar

import cv2
import numpy as np
from numpy.typing import NDArray

from andon.engine.errors import InputError

Image = NDArray[np.uint8]
T = TypeVar("T")

# How long stop() waits for a capture thread to end before giving up with an error.
STOP_TIMEOUT_S = 5.0


class CaptureError(RuntimeError):
    """A capture device or file failed: could not be opened, a read failed, a render callable
    raised. `source` names the source."""

    def __init__(self, message: str, source: str) -> None:
        self.source = source
        self.message = message
        super().__init__(f"{source}: {message}")


class EndOfStream(CaptureError):
    """A finite source (video file, image folder) has delivered its last frame."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One captured image.

    image : (h, w, 3) uint8 RGB.
    capture_time : seconds, `time.monotonic()` clock, when the frame was captured.
    index : the frame's number in its source, from 0 (gaps are frames never delivered).
    """

    image: Image
    capture_time: float
    index: int


@dataclass(frozen=True, eq=False)
class StereoFrame:
    """A left and a right frame taken (within the pairing tolerance) at the same moment."""

    left: Frame
    right: Frame

    @property
    def capture_time(self) -> float:
        """Mean of the two capture times, seconds (monotonic clock)."""
        return 0.5 * (self.left.capture_time + self.right.capture_time)

    @property
    def skew(self) -> float:
        """right.capture_time − left.capture_time, seconds."""
        return self.right.capture_time - self.left.capture_time


def _as_rgb(image: object, what: str, source: str) -> Image:
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3 or arr.size == 0:
        raise CaptureError(
            f"expected {what} as an (h, w, 3) uint8 RGB array, got {arr.shape} {arr.dtype}",
            source,
        )
    return arr


class _CaptureThread(ABC, Generic[T]):
    """A thread that produces items and keeps only the newest, behind a lock and a condition.

    Subclasses implement `_open()` (in the thread; raise CaptureError when the device cannot
    be opened), `_next()` (block until the next item; raise EndOfStream at the end) and
    `_close()` (always called, in the thread). `_wait_until(t)` sleeps until monotonic time t
    unless asked to stop. A source runs once: start, read, stop; a second start is an error.
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self._cond = threading.Condition(threading.Lock())
        self._stopping = threading.Event()
        self._opened = threading.Event()
        self._thread: threading.Thread | None = None
        self._item: T | None = None
        self._unread = False
        self._error: CaptureError | None = None
        self._open_error: CaptureError | None = None
        self._captured = 0
        self._delivered = 0
        self._dropped = 0

    # --- counters ---
    @property
    def frames_captured(self) -> int:
        """Items produced by the thread so far."""
        with self._cond:
            return self._captured

    @property
    def frames_delivered(self) -> int:
        """Items returned by `latest()` so far."""
        with self._cond:
            return self._delivered

    @property
    def frames_dropped(self) -> int:
        """Items overwritten by a newer one before anyone read them."""
        with self._cond:
            return self._dropped

    @property
    def running(self) -> bool:
        """Whether the capture thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    # --- lifecycle ---
    def start(self) -> None:
        """Start the thread and open the device; raises CaptureError if it cannot be opened."""
        if self._thread is not None:
            raise CaptureError(
                "expected a source that was not started yet, got a second start", self.name
            )
        self._thread = threading.Thread(target=self._run, name=f"capture {self.name}", daemon=False)
        self._thread.start()
        self._opened.wait()
        if self._open_error is not None:
            self.stop()
            raise self._open_error

    def stop(self) -> None:
        """Ask the thread to stop and join it (safe to call twice)."""
        self._stopping.set()
        with self._cond:
            self._cond.notify_all()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(STOP_TIMEOUT_S)
            if thread.is_alive():
                raise CaptureError(
                    f"capture thread did not stop within {STOP_TIMEOUT_S} s", self.name
                )

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # --- reading ---
    def latest(self, timeout: float | None = None) -> T:
        """The newest item not read before, waiting up to `timeout` seconds (None: forever)
        for one. Raises the source's CaptureError (EndOfStream at the end) once no unread
        item is left (the last frames of a file are still delivered), TimeoutError when none
        came in time, CaptureError if not started or already stopped."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                if self._thread is None or self._stopping.is_set():
                    raise CaptureError("expected a started source, got one not running", self.name)
                if self._unread:
                    self._unread = False
                    self._delivered += 1
                    assert self._item is not None
                    return self._item
                if self._error is not None:
                    raise self._error.with_traceback(None)
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    raise TimeoutError(f"{self.name}: no new frame within {timeout} s")
                self._cond.wait(remaining)

    # --- thread side ---
    def _run(self) -> None:
        try:
            try:
                self._open()
            except BaseException as exc:
                self._open_error = self._as_capture_error(exc)
                self._fail(self._open_error)
                return
            finally:
                self._opened.set()
            while not self._stopping.is_set():
                item = self._next()
                if item is None:  # asked to stop while waiting
                    break
                self._publish(item)
        except BaseException as exc:  # a device or render callable raising: hand it over
            self._fail(self._as_capture_error(exc))
        finally:
            try:
                self._close()
            finally:
                with self._cond:
                    self._cond.notify_all()

    def _as_capture_error(self, exc: BaseException) -> CaptureError:
        if isinstance(exc, CaptureError):
            return exc
        error = CaptureError(f"{type(exc).__name__}: {exc}", self.name)
        error.__cause__ = exc
        return error

    def _publish(self, item: T) -> None:
        with self._cond:
            if self._unread:
                self._dropped += 1
            self._item = item
            self._unread = True
            self._captured += 1
            self._cond.notify_all()

    def _fail(self, error: CaptureError) -> None:
        with self._cond:
            self._error = error
            self._cond.notify_all()

    def _wait_until(self, t: float) -> bool:
        """Sleep until monotonic time t; False if asked to stop meanwhile."""
        delay = t - time.monotonic()
        if delay > 0:
            return not self._stopping.wait(delay)
        return not self._stopping.is_set()

    def _open(self) -> None:
        """Open the device (in the capture thread)."""

    @abstractmethod
    def _next(self) -> T | None:
        """Block until the next item; None if asked to stop while waiting."""

    def _close(self) -> None:
        """Release the device (in the capture thread, always called)."""


class FrameSource(_CaptureThread[Frame]):
    """Base of the mono sources: a thread delivering `Frame`s, newest wins.

    `fps` is the nominal frame rate (None if unpaced or unknown), used by `StereoCapture` for
    its default pairing tolerance.
    """

    fps: float | None = None

    def _frame(self, image: Image, capture_time: float) -> Frame:
        return Frame(image=image, capture_time=capture_time, index=self._captured)


class _OpenCVSource(FrameSource):
    """Shared reading of a cv2.VideoCapture (device or file)."""

    _cap: cv2.VideoCapture | None = None

    def _read_bgr(self) -> tuple[bool, Image | None, float]:
        assert self._cap is not None
        if not self._cap.grab():
            return False, None, time.monotonic()
        t = time.monotonic()  # right after the grab, the closest to exposure we see
        ok, bgr = self._cap.retrieve()
        return bool(ok), np.asarray(bgr, dtype=np.uint8) if ok else None, t

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class CameraSource(_OpenCVSource):
    """A camera by device index (cv2.VideoCapture). size : requested (width, height); fps :
    requested rate. The device paces itself; `fps` reads back what the driver reports."""

    def __init__(
        self,
        index: int,
        size: tuple[int, int] | None = None,
        fps: float | None = None,
        api: int = cv2.CAP_ANY,
    ) -> None:
        super().__init__(f"camera {index}")
        self.index = int(index)
        self.requested_size = size
        self.requested_fps = fps
        self.api = api
        self.fps = fps

    def _open(self) -> None:
        cap = cv2.VideoCapture(self.index, self.api)
        if not cap.isOpened():
            cap.release()
            raise CaptureError("cannot open the camera (no such device, or busy)", self.name)
        if self.requested_size is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.requested_size[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.requested_size[1])
        if self.requested_fps is not None:
            cap.set(cv2.CAP_PROP_FPS, self.requested_fps)
        reported = cap.get(cv2.CAP_PROP_FPS)
        if reported and math.isfinite(reported) and reported > 0:
            self.fps = float(reported)
        self._cap = cap

    def _next(self) -> Frame:
        ok, bgr, t = self._read_bgr()
        if not ok or bgr is None:
            raise CaptureError("read failed (camera unplugged or stalled)", self.name)
        return self._frame(np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)), t)


def _check_fps(fps: float | None) -> float | None:
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise InputError(f"expected a positive frame rate, got {fps}", "fps")
    return fps


class VideoFileSource(_OpenCVSource):
    """Frames of a video file. fps : deliver at this rate (None: as fast as decoding allows);
    loop : start again at the end instead of raising EndOfStream. `file_fps` is the rate the
    file declares (after start)."""

    def __init__(self, path: str | Path, fps: float | None = None, loop: bool = False) -> None:
        p = Path(path)
        super().__init__(f"video {p}")
        if not p.is_file():
            raise InputError("expected an existing video file, got no such file", str(p))
        self.path = p
        self.fps = _check_fps(fps)
        self.loop = loop
        self.file_fps: float | None = None
        self._t0 = 0.0

    def _open(self) -> None:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise CaptureError("cannot open the video (unknown format or corrupt)", self.name)
        rate = cap.get(cv2.CAP_PROP_FPS)
        self.file_fps = float(rate) if rate and math.isfinite(rate) and rate > 0 else None
        self._cap = cap
        self._t0 = time.monotonic()

    def _next(self) -> Frame | None:
        if self.fps is not None and not self._wait_until(self._t0 + self._captured / self.fps):
            return None
        ok, bgr, t = self._read_bgr()
        if not ok and self.loop and self._captured > 0:
            assert self._cap is not None
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, bgr, t = self._read_bgr()
        if not ok or bgr is None:
            if self._captured == 0:
                raise CaptureError("read failed: the video has no readable frame", self.name)
            raise EndOfStream(f"end of file after {self._captured} frames", self.name)
        return self._frame(np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)), t)


class ImageFolderSource(FrameSource):
    """The images of a folder matching `pattern`, in sorted name order, as frames.
    fps : deliver at this rate (None: as fast as they load); loop : start again after the
    last. Every image must have the first one's size."""

    def __init__(
        self,
        folder: str | Path,
        pattern: str = "*",
        fps: float | None = None,
        loop: bool = False,
    ) -> None:
        root = Path(folder)
        super().__init__(f"images {root / pattern}")
        if not root.is_dir():
            raise InputError("expected an existing folder of images, got no such folder", str(root))
        self.files = [Path(f) for f in sorted(glob.glob(str(root / pattern))) if Path(f).is_file()]
        if not self.files:
            raise InputError(f"expected image files matching {pattern!r}, got none", str(root))
        self.fps = _check_fps(fps)
        self.loop = loop
        self._size: tuple[int, ...] | None = None
        self._t0 = 0.0

    def _open(self) -> None:
        self._t0 = time.monotonic()

    def _next(self) -> Frame | None:
        n = self._captured
        if n >= len(self.files) and not self.loop:
            raise EndOfStream(f"end of folder after {n} images", self.name)
        if self.fps is not None and not self._wait_until(self._t0 + n / self.fps):
            return None
        path = self.files[n % len(self.files)]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise CaptureError("expected a readable image, got an unreadable file", str(path))
        t = time.monotonic()
        if self._size is None:
            self._size = bgr.shape
        elif bgr.shape != self._size:
            raise CaptureError(
                f"expected {self._size[1]}x{self._size[0]} like the first image, got "
                f"{bgr.shape[1]}x{bgr.shape[0]}",
                str(path),
            )
        return self._frame(np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)), t)


class _FrameClock:
    """Frame times of a synthetic source: frame slot i is t = i / fps seconds after `epoch`
    (monotonic). A producer slower than fps skips the slots it missed."""

    def __init__(self, fps: float, epoch: float | None) -> None:
        checked = _check_fps(float(fps))
        assert checked is not None
        self.fps = checked
        self.epoch = epoch
        self._slot = 0

    def begin(self) -> float:
        """Fix the epoch (now, unless given) and return it."""
        if self.epoch is None:
            self.epoch = time.monotonic()
        return self.epoch

    def next_t(self) -> float:
        """t of the next slot not already past."""
        epoch = self.begin()
        behind = math.floor((time.monotonic() - epoch) * self.fps)
        self._slot = max(self._slot, behind)
        t = self._slot / self.fps
        self._slot += 1
        return t


class CallableSource(FrameSource):
    """Mono synthetic frames: `render(t)` → (h, w, 3) uint8 RGB for t = i / fps seconds after
    `epoch`, delivered at monotonic time epoch + t, which is the frame's capture_time.
    epoch : monotonic time of frame 0 (default: when started). A render slower than fps skips
    the frame times it missed."""

    def __init__(
        self, render: Callable[[float], Image], fps: float, epoch: float | None = None
    ) -> None:
        super().__init__(f"callable {getattr(render, '__name__', 'render')}")
        self.render = render
        self._clock = _FrameClock(fps, epoch)
        self.fps = self._clock.fps

    @property
    def epoch(self) -> float | None:
        """Monotonic time of t = 0 (None until started unless given)."""
        return self._clock.epoch

    def _open(self) -> None:
        self._clock.begin()

    def _next(self) -> Frame | None:
        t = self._clock.next_t()
        epoch = self._clock.begin()
        if not self._wait_until(epoch + t):
            return None
        image = _as_rgb(self.render(t), "the rendered frame", self.name)
        return self._frame(image, epoch + t)


# --- stereo -------------------------------------------------------------------------------


class StereoSource(Protocol):
    """What the streaming loop reads: stereo frames, newest wins, as a context manager."""

    def latest(self, timeout: float | None = None) -> StereoFrame:
        """The newest stereo frame not read before (see `_CaptureThread.latest`)."""
        ...

    def start(self) -> None:
        """Start the capture thread(s); raise if a device cannot be opened."""
        ...

    def stop(self) -> None:
        """Stop and join the capture thread(s)."""
        ...

    def __enter__(self) -> StereoSource: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


class SyntheticSource(_CaptureThread[StereoFrame]):
    """Stereo synthetic frames: `render(t)` → (left, right), each (h, w, 3) uint8 RGB, for
    t = i / fps seconds after `epoch`; both frames get capture_time epoch + t and index i.
    epoch : monotonic time of frame 0 (default: when started)."""

    def __init__(
        self,
        render: Callable[[float], tuple[Image, Image]],
        fps: float,
        epoch: float | None = None,
    ) -> None:
        super().__init__(f"synthetic {getattr(render, '__name__', 'render')}")
        self.render = render
        self._clock = _FrameClock(fps, epoch)
        self.fps = self._clock.fps

    @property
    def epoch(self) -> float | None:
        """Monotonic time of t = 0 (None until started unless given)."""
        return self._clock.epoch

    def _open(self) -> None:
        self._clock.begin()

    def _next(self) -> StereoFrame | None:
        t = self._clock.next_t()
        epoch = self._clock.begin()
        if not self._wait_until(epoch + t):
            return None
        out = self.render(t)
        if not (isinstance(out, tuple | list) and len(out) == 2):
            raise CaptureError(
                f"expected render(t) to return (left, right), got {type(out).__name__}", self.name
            )
        left = _as_rgb(out[0], "the left frame", self.name)
        right = _as_rgb(out[1], "the right frame", self.name)
        i = self._captured
        return StereoFrame(Frame(left, epoch + t, i), Frame(right, epoch + t, i))


class SideBySideSource:
    """One device delivering both eyes side by side in each frame (left half = left eye).
    Wraps a FrameSource (its thread is the capture thread); both halves share the frame's
    capture_time and index. The frame width must be even."""

    def __init__(self, source: FrameSource) -> None:
        self.source = source
        self.name = f"side-by-side {source.name}"

    def start(self) -> None:
        """Start the wrapped source."""
        self.source.start()

    def stop(self) -> None:
        """Stop and join the wrapped source."""
        self.source.stop()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        """Whether the device's capture thread is alive."""
        return self.source.running

    @property
    def frames_captured(self) -> int:
        """Frames the device delivered so far."""
        return self.source.frames_captured

    @property
    def frames_dropped(self) -> int:
        """Frames of the device overwritten unread."""
        return self.source.frames_dropped

    def latest(self, timeout: float | None = None) -> StereoFrame:
        """The newest frame not read before, split into its halves (views, not copies)."""
        frame = self.source.latest(timeout)
        w = frame.image.shape[1]
        if w % 2:
            raise CaptureError(
                f"expected an even frame width to split in halves, got {w}", self.name
            )
        half = w // 2
        return StereoFrame(
            Frame(frame.image[:, :half], frame.capture_time, frame.index),
            Frame(frame.image[:, half:], frame.capture_time, frame.index),
        )


@dataclass(frozen=True)
class PairingStats:
    """Counters of a StereoCapture: pairs delivered, frames of each side discarded because no
    frame of the other side was within the tolerance, and frames each side's thread dropped
    because nobody read them in time."""

    pairs: int
    unmatched_left: int
    unmatched_right: int
    dropped_left: int
    dropped_right: int


class StereoCapture:
    """Pairs two FrameSources by capture time.

    tolerance : the largest |right − left| capture-time difference, seconds, accepted for a
        pair. Default: half the frame period of the faster source (from the sources' `fps`,
        known after start); InputError if neither has a nominal rate.
    `latest()` takes the newest unread frame of each side; while they are further apart than
    the tolerance, the older one is discarded (counted as unmatched) and the next frame of
    that side awaited. Pairing runs in the caller's thread; each source has its own capture
    thread.
    """

    def __init__(
        self, left: FrameSource, right: FrameSource, tolerance: float | None = None
    ) -> None:
        if tolerance is not None and not (math.isfinite(tolerance) and tolerance >= 0):
            raise InputError(f"expected a tolerance ≥ 0 seconds, got {tolerance}", "tolerance")
        self.left = left
        self.right = right
        self._requested_tolerance = tolerance
        self.tolerance: float | None = tolerance
        self._lock = threading.Lock()
        self._pairs = 0
        self._unmatched = [0, 0]

    def _default_tolerance(self) -> float:
        rates = [s.fps for s in (self.left, self.right) if s.fps]
        if not rates:
            raise InputError(
                "expected a pairing tolerance, or sources with a nominal frame rate, got "
                f"neither ({self.left.name}, {self.right.name} are unpaced)",
                "tolerance",
            )
        return 0.5 / max(rates)

    def start(self) -> None:
        """Start both sources (the right one is stopped again if the left fails)."""
        if self._requested_tolerance is None and not (self.left.fps or self.right.fps):
            self._default_tolerance()  # raises before any device is opened
        self.left.start()
        try:
            self.right.start()
        except BaseException:
            self.left.stop()
            raise
        if self._requested_tolerance is None:
            self.tolerance = self._default_tolerance()

    def stop(self) -> None:
        """Stop and join both sources."""
        try:
            self.left.stop()
        finally:
            self.right.stop()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    @property
    def stats(self) -> PairingStats:
        """Pairing and dropping counters so far."""
        with self._lock:
            return PairingStats(
                pairs=self._pairs,
                unmatched_left=self._unmatched[0],
                unmatched_right=self._unmatched[1],
                dropped_left=self.left.frames_dropped,
                dropped_right=self.right.frames_dropped,
            )

    def latest(self, timeout: float | None = None) -> StereoFrame:
        """The newest pair within the tolerance, waiting up to `timeout` seconds in all.
        Raises TimeoutError if no pair formed in time, or the sources' CaptureError."""
        if self.tolerance is None:
            raise CaptureError("expected a started capture, got one not running", "stereo capture")
        deadline = None if timeout is None else time.monotonic() + timeout

        def remaining() -> float | None:
            return None if deadline is None else max(0.0, deadline - time.monotonic())

        left = self.left.latest(remaining())
        right = self.right.latest(remaining())
        while True:
            skew = right.capture_time - left.capture_time
            if abs(skew) <= self.tolerance:
                with self._lock:
                    self._pairs += 1
                return StereoFrame(left, right)
            if skew < 0:  # right is older: it can only pair with a left frame already gone
                with self._lock:
                    self._unmatched[1] += 1
                right = self.right.latest(remaining())
            else:
                with self._lock:
                    self._unmatched[0] += 1
                left = self.left.latest(remaining())
