"""The renderer's fast default path: the pipelined ffmpeg writer (writer thread + bounded queue)
encodes exactly what the blocking writer encodes, and the x264 settings live in one place."""

from __future__ import annotations

import numpy as np
import pytest

from devkit.synthetic import walking_character
from renderer import FrameStream, RenderSettings, Scene
from renderer.encode import VideoWriter, encoder_args, read_video_frames
from renderer.errors import EncoderError
from renderer.settings import H264_CRF, H264_PRESET, H264_TUNE


def _frames(n: int = 30) -> list[np.ndarray]:
    with FrameStream(Scene([walking_character(n_frames=n)]), RenderSettings(width=160, height=120)) as fs:
        return [fs.frame(k) for k in range(fs.n_frames)]


def _write(path, frames, **kw) -> None:
    h, w = frames[0].shape[:2]
    with VideoWriter(path, w, h, 30.0, **kw) as vw:
        for f in frames:
            vw.write(f)


@pytest.mark.gl
@pytest.mark.usefixtures("gl")
@pytest.mark.parametrize("preset", [H264_PRESET, "veryfast"])
def test_pipelined_writer_decodes_to_the_same_frames_as_the_blocking_writer(tmp_path, preset):
    frames = _frames()
    _write(tmp_path / "pipe.mp4", frames, preset=preset, pipelined=True)
    _write(tmp_path / "block.mp4", frames, preset=preset, pipelined=False)
    a = list(read_video_frames(tmp_path / "pipe.mp4"))
    b = list(read_video_frames(tmp_path / "block.mp4"))
    assert len(a) == len(b) == len(frames)
    for k, (x, y) in enumerate(zip(a, b)):
        assert np.array_equal(x, y), f"decoded frame {k} differs between pipelined and blocking writes"
    assert (tmp_path / "pipe.mp4").read_bytes() == (tmp_path / "block.mp4").read_bytes()


def test_pipelined_writer_copies_each_frame_before_write_returns(tmp_path):
    rng = np.random.default_rng(0)
    frames = [np.full((64, 64, 3), 40 * k, dtype=np.uint8) for k in range(6)]
    buf = np.empty((64, 64, 3), dtype=np.uint8)
    with VideoWriter(tmp_path / "reuse.mp4", 64, 64, 30.0, pipelined=True, queue_frames=4) as vw:
        for f in frames:
            buf[:] = f
            vw.write(buf)              # the same array every time, changed right after write()
            buf[:] = rng.integers(0, 255, buf.shape, dtype=np.uint8)
    dec = list(read_video_frames(tmp_path / "reuse.mp4"))
    assert len(dec) == len(frames)
    for k, (d, f) in enumerate(zip(dec, frames)):
        assert np.abs(d.astype(int) - f.astype(int)).max() <= 3, f"frame {k} was overwritten in the queue"


def test_pipelined_writer_reports_a_failing_encoder_and_leaves_no_files(tmp_path):
    frame = np.zeros((64, 64, 3), dtype=np.uint8)
    with pytest.raises(EncoderError):
        with VideoWriter(tmp_path / "bad.mp4", 64, 64, 30.0, preset="no-such-preset", pipelined=True) as vw:
            for _ in range(200):
                vw.write(frame)
    assert list(tmp_path.iterdir()) == []


def test_x264_defaults_come_from_settings():
    assert RenderSettings().preset == H264_PRESET
    args = encoder_args("h264", None)
    assert args[args.index("-preset") + 1] == H264_PRESET
    assert args[args.index("-crf") + 1] == str(H264_CRF)
    if H264_TUNE:
        assert args[args.index("-tune") + 1] == H264_TUNE
    assert "-tune" not in encoder_args("h264", None, "veryfast", 0, None)


@pytest.mark.gl
@pytest.mark.usefixtures("gl")
def test_llvmpipe_rasterises_in_the_calling_thread_by_default_without_leaking_the_setting():
    import os
    import subprocess
    import sys

    code = ("import os; from renderer import FrameStream, RenderSettings, Scene; "
            "from devkit.synthetic import walking_character\n"
            "with FrameStream(Scene([walking_character(n_frames=3)]), RenderSettings(width=64, height=64)) as fs:\n"
            "    fs.frame(0)\n"
            "    r = fs.backend.renderer\n"
            "names = [open(f'/proc/self/task/{t}/comm').read().strip() for t in os.listdir('/proc/self/task')]\n"
            "print(r, sum(n.startswith('llvmpipe') for n in names), os.environ.get('LP_NUM_THREADS'))\n")
    env = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert out.returncode == 0, out.stderr
    line = out.stdout.strip().splitlines()[-1]
    if "llvmpipe" not in line.split()[0]:
        pytest.skip(f"not llvmpipe: {line}")
    assert line.endswith(" 0 None"), f"expected no llvmpipe worker threads and no LP_NUM_THREADS left: {line}"
