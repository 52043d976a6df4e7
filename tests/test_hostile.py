"""Hostile and careless inputs (issue 14): each is refused with one line naming the file and line or
key and what was expected (exit code 2 on the command line), quickly and in bounded memory, and
nothing is left behind. Job files, BVH files, command options and the output side."""

from __future__ import annotations

import errno
import gzip
import os
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from flowcore.motion import bvh as B
from flowcore.motion.bvh import BVHError, read_bvh
from flowcore.cli.main import main
from flowcore.base.defaults import MAX_SEED
from flowcore.base.errors import InputError, JobError, OutputError
from flowcore.batch.jobs import MAX_EXPANDED_TASKS, MAX_JOB_BYTES, load_job, parse_job

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "jobs" / "demo.yaml"
GEN = "tasks:\n  - id: walk\n    kind: generate\n    prompt: a person walks\n"


def job_err(text: str, tmp: Path, name: str = "j.yaml", **kw) -> JobError:
    (tmp / name).write_text(text)
    t = time.perf_counter()
    with pytest.raises(JobError) as ei:
        load_job(tmp / name, **kw)
    # a guard against expansion blow-ups (minutes, unbounded memory), not a speed claim: the shared
    # machine can be slow, a refusal that builds the expansion is slower by orders of magnitude
    assert time.perf_counter() - t < 30.0, "refusing took too long"
    assert str(ei.value).startswith(str(tmp / name)), ei.value
    return ei.value


def where(e: JobError) -> tuple[int | None, int | None]:
    return e.line, getattr(e, "column", None)


def cli(args: list[str], capsys) -> tuple[int, str]:
    try:
        rc = main(args)
    except SystemExit as exc:  # argparse refuses before any command runs
        rc = exc.code
    return rc, capsys.readouterr().err


# --------------------------------------------------------------------------------------------------
# Job files
# --------------------------------------------------------------------------------------------------

def test_sweep_product_is_counted_before_expanding(tmp_path):
    sweep = "".join(f"      {k}: [{', '.join(str(0.5 * i) for i in range(1, 11))}]\n"
                    for k in ("w_text", "w_skel", "seconds"))
    sweep += "      steps: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]\n      seed: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]\n"
    tracemalloc.start()
    try:
        e = job_err(GEN + "    samples: 1000\n    sweep:\n" + sweep, tmp_path)  # 10^8 tasks
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "expands into 10 (sweep w_text) x 10 (sweep w_skel)" in str(e) and "1000 (samples)" in str(e)
    assert f"limit of {MAX_EXPANDED_TASKS}" in str(e) and where(e) == (2, 5)
    assert peak < 50 << 20


@pytest.mark.parametrize("extra", ["", "    sweep: {tau_min: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95]}\n"])
def test_chained_samples_are_counted_before_expanding(tmp_path, extra):
    text = GEN + "    samples: 1000\n  - id: ed\n    kind: edit\n    source: walk\n    prompt: x\n    samples: 1000\n"
    e = job_err(text + extra, tmp_path)
    assert "task 'ed' expands into" in str(e) and "1000 (members of source 'walk')" in str(e)
    assert "after the 1000 tasks before it" in str(e) and where(e) == (6, 5)


def test_largest_allowed_expansion_still_validates(tmp_path):
    (tmp_path / "j.yaml").write_text(GEN + "    samples: 1000\n  - id: ed\n    kind: edit\n    source: walk\n"
                                     "    prompt: x\n    sweep: {tau_min: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]}\n")
    assert len(load_job(tmp_path / "j.yaml").tasks) == 10_000


def test_job_file_kinds_and_sizes(tmp_path):
    t = time.perf_counter()
    if Path("/dev/zero").exists():
        with pytest.raises(JobError, match="/dev/zero: job file is a character device; expected a regular file"):
            load_job("/dev/zero")
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)  # opening it for reading would block forever: it is never opened
    with pytest.raises(JobError, match="job file is a named pipe"):
        load_job(fifo)
    with pytest.raises(JobError, match="job file is a folder"):
        load_job(tmp_path)
    big = tmp_path / "big.yaml"
    with open(big, "wb") as f:
        f.truncate(MAX_JOB_BYTES + 1)  # sparse: nothing is written, nothing may be read
    with pytest.raises(JobError, match="larger than the 4 MiB limit"):
        load_job(big)
    assert time.perf_counter() - t < 2.0


def test_nul_byte_and_control_characters(tmp_path):
    e = job_err(GEN.replace("walks", "wa\0lks"), tmp_path)
    assert "control character '\\x00' is not allowed" in str(e) and where(e) == (4, 24)
    e = job_err(GEN.replace("walks", "wa\x1blks"), tmp_path)
    assert "'\\x1b'" in str(e) and where(e) == (4, 24)


@pytest.mark.parametrize("text", [
    "tasks: " + "[" * 500 + "]" * 500 + "\n",
    "tasks: " + "{a: " * 300 + "1" + "}" * 300 + "\n",
    "tasks:\n" + "".join("  " * i + "-\n" for i in range(1, 400)),  # block style: no brackets to count
    "tasks:\n" + "".join("  " * i + f"k{i}:\n" for i in range(1, 1200)),
    "tasks: " + "[']'," * 20000 + "1" + "]" * 20000 + "\n",  # brackets in quotes do not hide the depth
])
def test_deep_nesting_is_a_job_error(tmp_path, text):
    e = job_err(text, tmp_path)
    assert "nested more than 64 levels deep" in str(e) and e.line is not None


def test_brackets_in_text_are_not_nesting(tmp_path):
    (tmp_path / "j.yaml").write_text(GEN.replace("a person walks", "'" + "[" * 100 + "'"))
    assert load_job(tmp_path / "j.yaml").tasks["walk"].params["prompt"] == "[" * 100


def test_too_many_values_stop_the_composer(tmp_path):
    e = job_err("x: [" + ",".join(["1"] * 1_000_000) + "]\n" + GEN, tmp_path)  # 2 MB, a million values: < 2 s
    assert "document too large: more than 100000 values" in str(e) and e.line == 1


def test_seeds_are_bounded_by_what_the_generator_takes(tmp_path):
    for seed in ("100000000000000000000000000000", str(2 ** 63), "-1"):
        e = job_err(GEN + f"    seed: {seed}\n", tmp_path)
        assert "tasks[0].seed" in str(e) and where(e) == (5, 11)
    e = job_err("defaults: {seed: 99999999999999999999}\n" + GEN, tmp_path)
    assert "defaults.seed" in str(e)
    (tmp_path / "ok.yaml").write_text(GEN + f"    seed: {MAX_SEED}\n    samples: 1000\n")
    job = load_job(tmp_path / "ok.yaml")
    assert max(t.params["seed"] for t in job.tasks.values()) == MAX_SEED + 999 < 2 ** 63 - 1
    import torch

    torch.Generator().manual_seed(MAX_SEED + 999)  # what the run does with it: no overflow


SECRET = "root:x:0:0:secret-first-line:/root:/bin/bash\n"


def test_bvh_symlink_to_another_file_is_refused_without_its_contents(tmp_path):
    secret = tmp_path / "passwd"
    secret.write_text(SECRET * 3)
    (tmp_path / "clip.bvh").symlink_to(secret)
    e = job_err("tasks:\n  - {id: a, kind: import, source: clip.bvh}\n", tmp_path)
    assert "is not a BVH file" in str(e) and f"a symlink to {secret}" in str(e)
    assert "root:x" not in str(e) and "secret" not in str(e).replace(str(secret), "")
    # the reader says the same, without quoting (so a run's page or run.json cannot carry it)
    with pytest.raises(BVHError) as ei:
        read_bvh(tmp_path / "clip.bvh")
    assert "not a BVH file" in str(ei.value) and "root:x" not in str(ei.value)
    for name, data in (("x.npz", b"root:x:0"), ("x.bvh.gz", b"root:x:0")):
        (tmp_path / name).write_bytes(data)
        e = job_err(f"tasks:\n  - {{id: a, kind: import, source: {name}}}\n", tmp_path)
        assert "root:x" not in str(e) and ("not a .npz" in str(e) or "not gzip" in str(e))


def test_missing_data_file_says_how_to_set_the_data_root(tmp_path):
    e = job_err("tasks:\n  - {id: a, kind: import, source: '${data_root}/nope/x.bvh.gz'}\n", tmp_path,
                data_root=tmp_path / "no-such-root")
    assert "file not found" in str(e) and "--data-root" in str(e) and "$FLOWREEL_DATA_ROOT" in str(e)
    assert "which does not exist" in str(e)
    e = job_err("tasks:\n  - {id: a, kind: generate, prompt: x, skeleton: '${data_root}/mixamo/Zed'}\n", tmp_path,
                data_root=tmp_path / "no-such-root")
    assert "character folder not found" in str(e) and "--data-root" in str(e)
    e = job_err("tasks:\n  - {id: a, kind: import, source: nope.bvh}\n", tmp_path)  # not under the root
    assert "file not found" in str(e) and "--data-root" not in str(e)


def test_folder_fifo_and_broken_symlink_as_source_say_what_they_are(tmp_path):
    (tmp_path / "d.bvh").mkdir()
    os.mkfifo(tmp_path / "f.bvh")
    (tmp_path / "l.bvh").symlink_to(tmp_path / "gone.bvh")
    for name, what in (("d.bvh", "is a folder"), ("f.bvh", "is a named pipe (FIFO)"), ("l.bvh", "broken symlink")):
        e = job_err(f"tasks:\n  - {{id: a, kind: import, source: {name}}}\n", tmp_path)
        assert what in str(e) and where(e) == (2, 35), e


# A property test: random mutations of the demo job never raise anything but JobError, quickly.

DEMO_TEXT = DEMO.read_text()
DEMO_DATA = yaml.safe_load(DEMO_TEXT)
HOSTILE = st.one_of(
    st.integers(min_value=-(2 ** 70), max_value=2 ** 70), st.floats(allow_nan=False), st.booleans(), st.none(),
    st.text(max_size=40), st.sampled_from(["${data_root}/x.bvh", "../../etc/passwd", "/dev/zero", "walk",
                                           "walk__sample-1", ".bvh", "default", "tall", "nan", "1e309"]),
    st.lists(st.integers(-3, 2000), max_size=5), st.dictionaries(st.text(max_size=8), st.integers(), max_size=3),
)


def _paths(data, prefix=()):
    yield prefix
    if isinstance(data, dict):
        for k, v in data.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            yield from _paths(v, prefix + (i,))


ALL_PATHS = list(_paths(DEMO_DATA))[1:]


@st.composite
def mutated_jobs(draw) -> str:
    kind = draw(st.sampled_from(["value", "value", "key", "drop", "sweep", "text"]))
    if kind == "text":  # byte-level edits of the YAML text
        text = DEMO_TEXT
        for _ in range(draw(st.integers(1, 6))):
            i = draw(st.integers(0, len(text)))
            op = draw(st.sampled_from(["del", "ins", "dup"]))
            if op == "del":
                text = text[:i] + text[i + draw(st.integers(1, 40)):]
            elif op == "ins":
                text = text[:i] + draw(st.sampled_from(["[", "{", "]", ":", "- ", "\n", "  ", "&a ", "*a", "!!python/object ",
                                                        "\x00", "\t", "'", '"', "<<: ", "? ", "|\n", "1e400",
                                                        "\x1b", "\ufeff", "%YAML 1.1\n", "---\n"])) + text[i:]
            else:
                line = draw(st.integers(0, text.count("\n")))
                lines = text.split("\n")
                text = "\n".join(lines[:line] + [lines[min(line, len(lines) - 1)]] + lines[line:])
        return text
    data = yaml.safe_load(DEMO_TEXT)
    path = draw(st.sampled_from(ALL_PATHS))
    parent = data
    for p in path[:-1]:
        parent = parent[p]
    last = path[-1]
    if kind == "value":
        parent[last] = draw(HOSTILE)
    elif kind == "key" and isinstance(parent, dict):
        parent[draw(st.text(max_size=12))] = parent.pop(last)
    elif kind == "drop":
        del parent[last]
    elif kind == "sweep":
        task = data["tasks"][draw(st.integers(0, len(data["tasks"]) - 1))]
        key = draw(st.sampled_from(["tau_min", "seed", "steps", "w_skel", "prompt", "seconds", "samples", "id"]))
        task.setdefault("sweep", {})[key] = draw(st.lists(HOSTILE, min_size=0, max_size=30))
        if draw(st.booleans()):
            task["samples"] = draw(st.integers(1, 1000))
    return yaml.safe_dump(data, sort_keys=False, allow_unicode=draw(st.booleans()))


@settings(max_examples=int(os.environ.get("FLOWREEL_JOB_FUZZ_EXAMPLES", "200")), deadline=3000,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(text=mutated_jobs())
def test_fuzz_mutated_demo_job_raises_only_job_errors(text: str) -> None:
    t = time.perf_counter()
    try:
        parse_job(text, DEMO)
        event("valid")
    except JobError as exc:
        event("JobError")
        assert str(exc).startswith(str(DEMO)), exc
    assert time.perf_counter() - t < 3.0


# --------------------------------------------------------------------------------------------------
# BVH
# --------------------------------------------------------------------------------------------------

def _hier(n_joints: int, channels: bool = True) -> str:
    ch = "CHANNELS 3 Zrotation Xrotation Yrotation\n" if channels else ""
    s = "HIERARCHY\nROOT j0\n{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
    s += "".join(f"JOINT j{i}\n{{\nOFFSET 0 1 0\n{ch}" for i in range(1, n_joints))
    return s + "End Site\n{\nOFFSET 0 1 0\n}\n" + "}\n" * n_joints


def _bvh(tmp: Path, frames: int = 3, frame_time: str = "0.0333333", n_joints: int = 3, value: str = "1.5",
         name: str = "m.bvh", rows: list[str] | None = None) -> Path:
    n_ch = 6 + 3 * (n_joints - 1)
    if rows is None:
        rows = [" ".join([value] * n_ch)] * frames
    p = tmp / name
    p.write_text(_hier(n_joints) + f"MOTION\nFrames: {frames}\nFrame Time: {frame_time}\n" + "\n".join(rows) + "\n")
    return p


def _line(path: Path, needle: str, nth: int = 1) -> int:
    """1-based number of the nth line of a (plain or gzip) file that starts with `needle`."""
    op = gzip.open if path.suffix == ".gz" else open
    with op(path, "rt") as f:
        for i, line in enumerate(f, 1):
            if line.startswith(needle):
                nth -= 1
                if nth == 0:
                    return i
    raise AssertionError(needle)


def _gzip_bomb(tmp: Path, declared: int | None, mib: int = 64) -> tuple[Path, int]:
    n_ch = 6 + 3 * 21
    line = (" ".join(["12.345678"] * n_ch) + "\n").encode()
    n_lines = (mib << 20) // len(line)
    p = tmp / "bomb.bvh.gz"
    with gzip.open(p, "wb", compresslevel=1) as g:
        g.write((_hier(22) + f"MOTION\nFrames: {declared or n_lines}\nFrame Time: 0.0333333\n").encode())
        block = line * 1000
        for _ in range(n_lines // 1000):
            g.write(block)
    return p, n_lines


def test_gzip_bomb_with_a_lying_frame_count_stops_early(tmp_path):
    p, _ = _gzip_bomb(tmp_path, declared=2000, mib=128)
    assert p.stat().st_size < 4 << 20
    tracemalloc.start()
    t = time.perf_counter()
    try:
        with pytest.raises(BVHError, match="more text than 2000 frames x 69 channels can fill"):
            read_bvh(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - t < 2.0
    assert peak < 64 << 20  # the 128 MiB of text were never all decompressed (27 MiB were)


def test_too_many_values_are_refused_from_the_header(tmp_path, monkeypatch):
    monkeypatch.setattr(B, "MAX_VALUES", 1_000_000)
    p, n = _gzip_bomb(tmp_path, declared=None, mib=40)  # honest header, 40 MiB > the 16 MiB first read
    t = time.perf_counter()
    with pytest.raises(BVHError, match=f"{n} frames x 69 channels is more than the limit of 1000000") as ei:
        read_bvh(p)
    assert ei.value.line == _line(p, "Frames:") and time.perf_counter() - t < 2.0
    small = _bvh(tmp_path, frames=20_000, n_joints=22)  # read whole at once: the same check
    with pytest.raises(BVHError, match="is more than the limit of 1000000"):
        read_bvh(small)


def test_large_file_parses_in_chunks_into_one_array(tmp_path, monkeypatch):
    monkeypatch.setattr(B, "_CHUNK_CHARS", 1000)  # many chunks, boundaries inside lines
    rows = [" ".join(f"{(f * 12 + c) % 97 - 40.25:.4f}" for c in range(12)) for f in range(300)]
    b = read_bvh(_bvh(tmp_path, frames=300, rows=rows))
    want = np.array([[float(v) for v in r.split()] for r in rows])
    np.testing.assert_array_equal(b.motion, want)
    rows[250] = rows[250] + " 1.0"
    with pytest.raises(BVHError, match="frame 251 has 13 values, expected 12") as ei:
        p = _bvh(tmp_path, frames=300, rows=rows)
        read_bvh(p)
    assert ei.value.line == _line(p, "Frame Time") + 251


@pytest.mark.parametrize("ft,fps", [("3600", "0.000278"), ("1e300", "1e-300"), ("1e-300", "1e+300"),
                                    ("0.00028", "3.57e+03"), ("2", "0.5"), ("0.0009", "1.11e+03")])
def test_absurd_frame_time_is_refused(tmp_path, ft, fps):
    p = _bvh(tmp_path, frame_time=ft)
    with pytest.raises(BVHError, match=r"expected 1 to 1000 fps \(Frame Time 0.001 to 1\)") as ei:
        read_bvh(p)
    assert f"is {fps} fps" in str(ei.value) and ei.value.line == _line(p, "Frame Time")


@pytest.mark.parametrize("ft", ["1", "0.001", "0.0333333"])
def test_frame_time_bounds_are_inclusive(tmp_path, ft):
    assert read_bvh(_bvh(tmp_path, frame_time=ft)).n_frames == 3


@pytest.mark.parametrize("value", ["1e300", "-2e7", "1e309", "inf", "nan"])
def test_huge_or_non_finite_motion_values_name_their_line(tmp_path, value):
    rows = [" ".join(["1.5"] * 12)] * 3
    rows[1] = " ".join(["1.5"] * 5 + [value] + ["1.5"] * 6)
    p = _bvh(tmp_path, rows=rows)
    with pytest.raises(BVHError, match="out of range|non-finite") as ei:
        read_bvh(p)
    assert ei.value.line == _line(p, "Frame Time") + 2 and str(ei.value).startswith(str(tmp_path / "m.bvh"))


def test_huge_offset_is_refused(tmp_path):
    p = _bvh(tmp_path)
    p.write_text(p.read_text().replace("OFFSET 0 1 0", "OFFSET 0 1e300 0", 1))
    with pytest.raises(BVHError, match="out of range") as ei:
        read_bvh(p)
    assert ei.value.line == _line(p, "OFFSET 0 1e300 0")


def test_fifo_folder_and_device_are_not_opened(tmp_path):
    os.mkfifo(tmp_path / "f.bvh")
    with pytest.raises(BVHError, match="is a named pipe"):
        read_bvh(tmp_path / "f.bvh")
    (tmp_path / "d.bvh").mkdir()
    with pytest.raises(BVHError, match="is a folder"):
        read_bvh(tmp_path / "d.bvh")
    if Path("/dev/zero").exists():
        with pytest.raises(BVHError, match="is a device"):
            read_bvh("/dev/zero")


def test_zero_frames_are_refused_where_motion_is_needed(tmp_path, capsys):
    p = _bvh(tmp_path, frames=0, rows=[])
    assert read_bvh(p).n_frames == 0  # the reader itself accepts a hierarchy-only file (a T-pose)
    rc, err = cli(["convert", str(p), str(tmp_path / "out.npz")], capsys)
    assert rc == 2 and "m.bvh: the motion has no frames" in err and not (tmp_path / "out.npz").exists()
    from flowcore.cli.common import load_source
    from flowcore.motion.loading import load_motion

    load_motion(p).save(tmp_path / "z.npz")  # a 0-frame motion file (as older versions wrote)
    with pytest.raises(InputError, match="z.npz: the motion has no frames"):
        load_source(str(tmp_path / "z.npz"))
    from flowcore.cli.render import load_motion_checked

    with pytest.raises(InputError, match="z.npz: the motion has no frames"):
        load_motion_checked(str(tmp_path / "z.npz"))


@pytest.mark.parametrize("key,value,msg", [("fps", 1e300, r"key 'fps' is 1e\+300; expected 1 to 1000"),
                                           ("fps", 1e-300, "expected 1 to 1000 frames per second"),
                                           ("root_pos", 1e300, "key 'root_pos' holds non-finite values")])
@pytest.mark.filterwarnings("ignore:.*character height")  # the 3-joint test skeleton is tiny on purpose
def test_motion_files_with_absurd_values_are_refused(tmp_path, key, value, msg):
    from flowcore.motion.motion import Motion
    from flowcore.motion.loading import load_motion

    load_motion(_bvh(tmp_path)).save(tmp_path / "m.npz")
    with np.load(tmp_path / "m.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays[key] = np.full_like(arrays[key], value)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(InputError, match=msg) as ei:
        Motion.load(tmp_path / "bad.npz")
    assert str(ei.value).startswith(str(tmp_path / "bad.npz"))


def test_long_static_chain_is_warned(tmp_path, capsys):
    n = 1001
    p = _bvh(tmp_path, frames=2, n_joints=n, value="0")
    rc, err = cli(["convert", str(p), str(tmp_path / "c.npz")], capsys)
    assert rc == 0 and "1000 motionless joints with one child each (j0 ... j999) were dropped" in err


# --------------------------------------------------------------------------------------------------
# Commands (each refused before any model loads)
# --------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("args,msg", [
    (["--seconds", "nan"], "--seconds must be a finite number, got nan"),
    (["--seconds", "inf"], "--seconds must be a finite number"),
    (["--seconds", "7200"], "--seconds <= 3600"),
    (["--frames", "1000000"], "--frames <= 100000"),
    (["--w-text", "nan"], "--w-text must be a finite number"),
    (["--samples", "0"], "1 <= --samples <= 1000, got 0"),
    (["--samples", "100000"], "--samples <= 1000, got 100000"),
    (["--seed", "1e29"], "seed must be a whole number"),
    (["--seed", "100000000000000000000000000000"], "seed must be in 0..4611686018427387904"),
    (["--seed", "-1"], "seed must be in 0.."),
    (["--order", "XXY"], "rotation order must be a permutation of XYZ"),
])
def test_generate_options(args, msg, capsys, tmp_path):
    t = time.perf_counter()
    rc, err = cli(["generate", "--prompt", "x", "--out", str(tmp_path / "o"), *args], capsys)
    assert rc == 2 and msg in err and "Traceback" not in err, err
    assert time.perf_counter() - t < 5.0 and not (tmp_path / "o").exists()


def test_out_naming_an_existing_file(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("keep me")
    for out, msg in ((f, "--out names an existing file"), (f / "sub", "is a file, so no folder can be made")):
        rc, err = cli(["generate", "--prompt", "x", "--frames", "2", "--out", str(out)], capsys)
        assert rc == 2 and msg in err and "Traceback" not in err
    assert f.read_text() == "keep me"


@pytest.mark.parametrize("cmd", ["convert", "edit", "retarget"])
def test_other_commands_refuse_bad_order_and_numbers(cmd, capsys, tmp_path):
    src = _bvh(tmp_path)
    base = {"convert": ["convert", str(src), str(tmp_path / "o.npz")],
            "edit": ["edit", "--source", str(src), "--prompt", "y"],
            "retarget": ["retarget", "--source", str(src), "--target-skeleton", "tall"]}[cmd]
    rc, err = cli(base + ["--order", "XXY"], capsys)
    assert rc == 2 and "permutation of XYZ" in err
    if cmd == "convert":
        for fps in ("1e-300", "0.00028", "1e300", "nan"):
            rc, err = cli(base + ["--fps", fps], capsys)
            assert rc == 2 and "fps must be in 1..1000" in err
        assert not (tmp_path / "o.npz").exists()
    else:
        rc, err = cli(base + ["--start", "nan"], capsys)
        assert rc == 2 and "--start must be a finite number" in err
        rc, err = cli(base + ["--seed", "1e29"], capsys)
        assert rc == 2 and "seed must be a whole number" in err


def test_commands_say_what_a_folder_or_fifo_source_is(capsys, tmp_path):
    os.mkfifo(tmp_path / "f.bvh")
    (tmp_path / "d.bvh").mkdir()
    for name, msg in (("f.bvh", "not a regular file"), ("d.bvh", "a folder")):
        rc, err = cli(["retarget", "--source", str(tmp_path / name), "--target-skeleton", "tall",
                       "--method", "copy", "--out", str(tmp_path / "o")], capsys)
        assert rc == 2 and msg in err, err


# --------------------------------------------------------------------------------------------------
# Runs and the output side (import-only jobs, no video: no model, no renderer)
# --------------------------------------------------------------------------------------------------

WALK = "${data_root}/bandai2/data/dataset-2_walk_normal_001.bvh.gz"
RUN = "${data_root}/mixamo/Kaya/Running.bvh.gz"


def _import_job(tmp: Path, study: bool = False) -> Path:
    text = f"""name: hj
defaults:
  render: {{video: false}}
tasks:
  - {{id: walk, kind: import, source: "{WALK}", prompt: a person walks, seconds: 0.5}}
  - {{id: run, kind: import, source: "{RUN}", prompt: a person runs, seconds: 0.5}}
"""
    (tmp / "hj.yaml").write_text(text)
    return tmp / "hj.yaml"


@pytest.mark.data
def test_run_only_is_not_failed_by_tasks_not_asked_for(tmp_path, data_root, capsys):
    job = _import_job(tmp_path)
    rc, err = cli(["run", str(job), "--out-root", str(tmp_path / "out"), "--data-root", str(data_root),
                   "--only", "walk"], capsys)
    assert rc == 0, err
    assert "missing" not in err
    assert (tmp_path / "out" / "hj" / "tasks" / "walk" / "motion.npz").is_file()
    assert not (tmp_path / "out" / "hj" / "tasks" / "run").exists()


@pytest.mark.data
def test_unwritable_output_root_is_one_line(tmp_path, data_root, capsys, monkeypatch):
    job = _import_job(tmp_path)
    f = tmp_path / "afile"
    f.write_text("")
    rc, err = cli(["run", str(job), "--out-root", str(f), "--data-root", str(data_root)], capsys)
    assert rc == 2 and "Traceback" not in err and str(f) in err
    # a read-only folder (root ignores permissions, so the file system's answer is simulated)
    import tempfile

    def ro(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system", str(tmp_path / "ro" / "hj"))

    monkeypatch.setattr(tempfile, "mkstemp", ro)
    rc, err = cli(["run", str(job), "--out-root", str(tmp_path / "ro"), "--data-root", str(data_root)], capsys)
    assert rc == 2 and "Read-only file system" in err and "--out-root" in err and err.count("\n") == 1, err


@pytest.mark.data
def test_disk_full_names_the_file_and_a_rerun_cleans_up(tmp_path, data_root, capsys, monkeypatch):
    from flowcore.motion import motion as M
    from flowcore.batch.runner import Runner
    import renderer.report as report

    job = load_job(_import_job(tmp_path), data_root=data_root)
    out = tmp_path / "out"
    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")  # as a write() says it: no file name

    monkeypatch.setattr(M, "save_motion", full)
    res = Runner(job, out, None, progress=False, pages=False).run()
    rec = res.records["walk"]
    assert rec.status == "failed" and "No space left on device" in rec.error
    assert str(out / "hj" / "tasks" / "walk") in rec.error and "free some space" in rec.error
    assert "No space left" in (out / "hj" / "tasks" / "walk" / "error.txt").read_text()
    monkeypatch.undo()

    # pages: a full disk while writing them is one OutputError naming the file, not a traceback
    def full_write(path, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(report, "write_index_page", full_write)
    with pytest.raises(OutputError, match="index.html: cannot write .*No space left on device; free some space"):
        Runner(job, out, None, progress=False).run()
    monkeypatch.undo()

    res = Runner(job, out, None, progress=False).run()  # space is back: right, and no stale error.txt
    assert res.ok and not list((out / "hj" / "tasks").glob("*/error.txt"))


@pytest.mark.data
def test_killed_study_build_leftovers_are_removed(tmp_path, data_root):
    from flowcore.batch.runner import Runner

    job = load_job(_import_job(tmp_path), data_root=data_root)
    work = tmp_path / "out" / "hj" / "study" / "s" / ".participant.k1ll3d"
    (work / "clips").mkdir(parents=True)
    (work / "clips" / "a.mp4").write_bytes(b"half")
    Runner(job, tmp_path / "out", None, progress=False, pages=False).run()
    assert not work.exists()


@pytest.mark.filterwarnings("ignore:.*character height")  # the 3-joint test skeleton is tiny on purpose
def test_zero_frame_import_fails_naming_the_file(tmp_path):
    from flowcore.motion.loading import load_motion
    from flowcore.batch.runner import Runner

    load_motion(_bvh(tmp_path, frames=0, rows=[])).save(tmp_path / "z.npz")
    (tmp_path / "j.yaml").write_text("tasks:\n  - {id: z, kind: import, source: z.npz, topology: full}\n")
    res = Runner(load_job(tmp_path / "j.yaml"), tmp_path / "out", None, progress=False, pages=False).run()
    rec = res.records["z"]
    assert rec.status == "failed" and f"{tmp_path / 'z.npz'}: the motion has no frames" in rec.error
