"""Capture sources: ordering, newest-frame-wins with drop counting, stereo pairing by time,
clean stop, and errors that reach the reader. Frames carry their number in their pixels
(green = 8 × index), written to lossless files in tmp_path."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from andon.client.capture import (
    CallableSource,
    CameraSource,
    CaptureError,
    EndOfStream,
    Frame,
    ImageFolderSource,
    SideBySideSource,
    StereoCapture,
    SyntheticSource,
    VideoFileSource,
)
from andon.engine.errors import InputError

W, H = 64, 48
RED, BLUE = 200, 50


def _rgb(i: int, w: int = W, h: int = H) -> np.ndarray:
    """Frame number i as an RGB image: red 200, green 8·i, blue 50."""
    img = np.empty((h, w, 3), np.uint8)
    img[:] = (RED, (8 * i) % 256, BLUE)
    return img


def _index(frame: Frame) -> int:
    """The number drawn into a frame by _rgb, checking the RGB order on the way."""
    img = frame.image
    assert img.shape[2] == 3 and img.dtype == np.uint8
    r, g, b = (float(img[..., c].mean()) for c in range(3))
    assert abs(r - RED) < 2 and abs(b - BLUE) < 2, f"not RGB: {r, g, b}"
    return round(g / 8)


def _write_folder(folder: Path, n: int, w: int = W) -> Path:
    folder.mkdir()
    for i in range(n):
        cv2.imwrite(str(folder / f"f{i:03d}.png"), cv2.cvtColor(_rgb(i, w), cv2.COLOR_RGB2BGR))
    return folder


def _write_video(path: Path, n: int) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"FFV1"), 30.0, (W, H))
    assert writer.isOpened()
    for i in range(n):
        writer.write(cv2.cvtColor(_rgb(i), cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def _wait_for(cond: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "timed out waiting"
        time.sleep(0.005)


def _capture_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("capture ")]


def _read_all(source: ImageFolderSource | VideoFileSource, pause: float = 0.0) -> list[Frame]:
    frames = []
    with pytest.raises(EndOfStream):
        while True:
            frames.append(source.latest(timeout=5.0))
            time.sleep(pause)
    return frames


# --- single sources -----------------------------------------------------------------------


def test_image_folder_delivers_every_frame_in_order_at_its_pace(tmp_path: Path) -> None:
    folder = _write_folder(tmp_path / "imgs", 8)
    with ImageFolderSource(folder, "*.png", fps=20) as source:
        frames = _read_all(source)
    assert [_index(f) for f in frames] == list(range(8))
    assert [f.index for f in frames] == list(range(8))
    assert source.frames_dropped == 0 and source.frames_captured == 8
    span = frames[-1].capture_time - frames[0].capture_time
    assert 0.30 < span < 0.50  # 7 periods of 50 ms
    assert all(b.capture_time > a.capture_time for a, b in itertools.pairwise(frames))


def test_video_file_newest_frame_wins(tmp_path: Path) -> None:
    video = _write_video(tmp_path / "v.avi", 12)
    with VideoFileSource(video) as source:
        _wait_for(lambda: source.frames_captured == 12 and not source.running)
        frame = source.latest(timeout=1.0)
        assert frame.index == 11 and _index(frame) == 11
        assert source.frames_dropped == 11
        with pytest.raises(EndOfStream, match="end of file after 12 frames"):
            source.latest(timeout=1.0)
    assert source.file_fps == pytest.approx(30.0)


def test_a_slow_reader_sees_drops_counted(tmp_path: Path) -> None:
    folder = _write_folder(tmp_path / "imgs", 30)
    with ImageFolderSource(folder, fps=200) as source:  # a frame every 5 ms
        frames = _read_all(source, pause=0.03)  # read every 30 ms
    indices = [f.index for f in frames]
    assert [_index(f) for f in frames] == indices
    assert all(b > a for a, b in itertools.pairwise(indices))
    assert source.frames_captured == 30
    assert source.frames_delivered + source.frames_dropped == 30
    assert source.frames_dropped >= 15  # about 25 expected
    assert indices[-1] == 29  # the last frame is still delivered before the end


def test_video_file_paced_and_looping(tmp_path: Path) -> None:
    video = _write_video(tmp_path / "v.avi", 3)
    with VideoFileSource(video, fps=100, loop=True) as source:
        frames = [source.latest(timeout=2.0) for _ in range(7)]
    indices = [f.index for f in frames]
    assert all(b > a for a, b in itertools.pairwise(indices))
    assert all(_index(f) == f.index % 3 for f in frames)
    assert indices[-1] >= 6  # went round the 3-frame file at least twice


def test_latest_times_out_when_no_new_frame_comes() -> None:
    with CallableSource(lambda t: _rgb(0), fps=2) as source:
        source.latest(timeout=2.0)  # frame 0 at the epoch
        t0 = time.monotonic()
        with pytest.raises(TimeoutError, match=r"no new frame within 0\.05 s"):
            source.latest(timeout=0.05)
        assert 0.04 < time.monotonic() - t0 < 0.4


@pytest.mark.parametrize("kind", ["folder", "video", "callable", "synthetic", "side-by-side"])
def test_with_block_stops_and_joins_the_thread(tmp_path: Path, kind: str) -> None:
    # Slow paces: stop must interrupt the wait for the next frame, not sit it out.
    if kind == "folder":
        source: object = ImageFolderSource(_write_folder(tmp_path / "f", 3), fps=0.2)
    elif kind == "video":
        source = VideoFileSource(_write_video(tmp_path / "v.avi", 3), fps=0.2)
    elif kind == "callable":
        source = CallableSource(lambda t: _rgb(1), fps=0.2)
    elif kind == "synthetic":
        source = SyntheticSource(lambda t: (_rgb(1), _rgb(2)), fps=0.2)
    else:
        source = SideBySideSource(ImageFolderSource(_write_folder(tmp_path / "s", 3), fps=0.2))
    assert _capture_threads() == []
    with source as s:  # type: ignore[attr-defined]
        s.latest(timeout=2.0)
        threads = _capture_threads()
        assert len(threads) == 1 and threads[0].is_alive() and not threads[0].daemon
        t0 = time.monotonic()
    assert time.monotonic() - t0 < 1.0
    assert not threads[0].is_alive() and _capture_threads() == []
    with pytest.raises(CaptureError, match="not running"):
        s.latest(timeout=0.1)


def test_missing_or_empty_inputs_are_input_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"nope\.avi: expected an existing video file"):
        VideoFileSource(tmp_path / "nope.avi")
    with pytest.raises(InputError, match=r"nofolder: expected an existing folder"):
        ImageFolderSource(tmp_path / "nofolder")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"expected image files matching '\*\.png', got none"):
        ImageFolderSource(tmp_path / "empty", "*.png")
    with pytest.raises(InputError, match="positive frame rate"):
        CallableSource(lambda t: _rgb(0), fps=0)


def test_a_file_that_cannot_be_opened_fails_the_with(tmp_path: Path) -> None:
    bad = tmp_path / "garbage.avi"
    bad.write_bytes(b"\x00not a video" * 100)
    source = VideoFileSource(bad)
    with pytest.raises(CaptureError, match=r"garbage\.avi: cannot open the video"), source:
        pass
    assert not source.running and _capture_threads() == []


def test_a_camera_that_does_not_exist_fails_the_with() -> None:
    source = CameraSource(97)
    with pytest.raises(CaptureError, match="camera 97: cannot open the camera"), source:
        pass
    assert _capture_threads() == []


def test_an_unreadable_image_surfaces_to_the_reader(tmp_path: Path) -> None:
    folder = _write_folder(tmp_path / "imgs", 2)
    (folder / "f001.png").write_bytes(b"broken")
    with ImageFolderSource(folder, fps=50) as source:
        assert _index(source.latest(timeout=2.0)) == 0
        with pytest.raises(CaptureError, match=r"f001\.png: expected a readable image"):
            source.latest(timeout=2.0)
        with pytest.raises(CaptureError, match=r"f001\.png"):  # and stays failed
            source.latest(timeout=0.1)


def test_images_of_another_size_are_an_error(tmp_path: Path) -> None:
    folder = _write_folder(tmp_path / "imgs", 1)
    cv2.imwrite(str(folder / "f001.png"), np.zeros((10, 10, 3), np.uint8))
    with ImageFolderSource(folder) as source:
        with pytest.raises(CaptureError, match=r"expected 64x48 like the first image, got 10x10"):
            while True:
                source.latest(timeout=2.0)


def test_render_errors_surface_with_their_cause() -> None:
    def boom(t: float) -> np.ndarray:
        raise ValueError("scene exploded")

    with CallableSource(boom, fps=50) as source:
        with pytest.raises(CaptureError, match="ValueError: scene exploded") as info:
            source.latest(timeout=2.0)
    assert isinstance(info.value.__cause__, ValueError)

    with CallableSource(lambda t: np.zeros((4, 4, 3), np.float32), fps=50) as source:
        with pytest.raises(CaptureError, match=r"\(h, w, 3\) uint8 RGB array, got \(4, 4, 3\)"):
            source.latest(timeout=2.0)


# --- stereo -------------------------------------------------------------------------------


def test_synthetic_source_times_and_pairs_its_frames() -> None:
    fps = 50.0

    def render(t: float) -> tuple[np.ndarray, np.ndarray]:
        i = round(t * fps)
        return _rgb(i), _rgb(i + 1)

    with SyntheticSource(render, fps=fps) as source:
        pairs = [source.latest(timeout=2.0) for _ in range(5)]
    epoch = source.epoch
    assert epoch is not None
    for p in pairs:
        slots = (p.left.capture_time - epoch) * fps
        assert abs(slots - round(slots)) < 1e-6  # on the frame grid
        assert _index(p.left) == round(slots) and _index(p.right) == round(slots) + 1
        assert p.skew == 0.0 and p.left.index == p.right.index
    assert all(b.capture_time > a.capture_time for a, b in itertools.pairwise(pairs))


def test_synthetic_source_rejects_a_bad_render() -> None:
    with SyntheticSource(lambda t: _rgb(0), fps=50) as source:  # type: ignore[arg-type, return-value]
        with pytest.raises(CaptureError, match=r"expected render\(t\) to return \(left, right\)"):
            source.latest(timeout=2.0)


def test_side_by_side_source_splits_each_frame(tmp_path: Path) -> None:
    folder = tmp_path / "sbs"
    folder.mkdir()
    for i in range(3):
        img = np.concatenate([_rgb(i), _rgb(i + 10)], axis=1)
        cv2.imwrite(str(folder / f"f{i}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    with SideBySideSource(ImageFolderSource(folder, fps=50)) as source:
        pairs = [source.latest(timeout=2.0) for _ in range(3)]
    for i, p in enumerate(pairs):
        assert p.left.image.shape == p.right.image.shape == (H, W, 3)
        assert (_index(p.left), _index(p.right)) == (i, i + 10)
        assert p.skew == 0.0 and p.left.index == p.right.index == i


def test_side_by_side_source_needs_an_even_width(tmp_path: Path) -> None:
    folder = _write_folder(tmp_path / "odd", 1, w=W + 1)
    with SideBySideSource(ImageFolderSource(folder)) as source:
        with pytest.raises(CaptureError, match=r"expected an even frame width .* got 65"):
            source.latest(timeout=2.0)


def _timed(offset: float, fps: float, epoch: float) -> CallableSource:
    """A source whose frame i shows i and is captured at epoch + offset + i / fps."""
    return CallableSource(lambda t: _rgb(round(t * fps)), fps=fps, epoch=epoch + offset)


def test_stereo_capture_pairs_within_half_a_frame_period() -> None:
    epoch = time.monotonic() + 0.05
    left, right = _timed(0.0, 25, epoch), _timed(0.004, 25, epoch)
    with StereoCapture(left, right) as cap:
        assert cap.tolerance == pytest.approx(0.02)  # half of 40 ms
        pairs = [cap.latest(timeout=2.0) for _ in range(6)]
    for p in pairs:
        assert p.skew == pytest.approx(0.004, abs=1e-9)
        assert _index(p.left) == _index(p.right) == p.left.index == p.right.index
    assert cap.stats.pairs == 6


def test_stereo_capture_discards_frames_without_a_partner() -> None:
    # Left runs at 40 fps, right at 20: only every second left frame has a partner.
    epoch = time.monotonic() + 0.05
    left, right = _timed(0.0, 40, epoch), _timed(0.0, 20, epoch)
    with StereoCapture(left, right, tolerance=0.002) as cap:
        pairs = [cap.latest(timeout=2.0) for _ in range(5)]
        stats = cap.stats
    for p in pairs:
        assert abs(p.skew) < 1e-9
        assert p.left.index == 2 * p.right.index
    assert stats.pairs == 5
    # Each pair after the first waited past one unpaired left frame (or found it dropped).
    assert stats.unmatched_left + stats.dropped_left >= 4


def test_stereo_capture_times_out_when_nothing_pairs() -> None:
    epoch = time.monotonic() + 0.02
    left, right = _timed(0.0, 50, epoch), _timed(0.01, 50, epoch)  # always 10 ms apart
    with StereoCapture(left, right, tolerance=0.005) as cap:
        with pytest.raises(TimeoutError):
            cap.latest(timeout=0.3)
        stats = cap.stats
    assert stats.pairs == 0
    assert stats.unmatched_left + stats.unmatched_right >= 5  # ~15 expected in 0.3 s


def test_stereo_capture_needs_a_tolerance_for_unpaced_sources(tmp_path: Path) -> None:
    a = ImageFolderSource(_write_folder(tmp_path / "a", 2))
    b = ImageFolderSource(_write_folder(tmp_path / "b", 2))
    with pytest.raises(InputError, match="expected a pairing tolerance"), StereoCapture(a, b):
        pass
    assert _capture_threads() == []
    with pytest.raises(InputError, match="tolerance ≥ 0"):
        StereoCapture(a, b, tolerance=-1.0)


def test_stereo_capture_passes_on_end_of_stream(tmp_path: Path) -> None:
    a = ImageFolderSource(_write_folder(tmp_path / "a", 2), fps=50)
    b = ImageFolderSource(_write_folder(tmp_path / "b", 5), fps=50)
    with StereoCapture(a, b, tolerance=0.5) as cap:
        with pytest.raises(EndOfStream, match="end of folder after 2 images"):
            while True:
                cap.latest(timeout=2.0)
    assert _capture_threads() == []
