"""Study packages rendered from real motions are blind by construction: nothing a participant can
read (bytes of every file, the clips' container metadata, the clips' pixels) names a label, task,
method or parameter, and the sides come from a secret kept in private/ (two builds with different
secrets differ in sides, not in anything else a participant can read but random tokens)."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from flowcore.batch import study as S
from flowcore.batch.jobs import parse_job

pytestmark = [pytest.mark.gl]

FPS = 15.0
N = 12
SPEC = {"width": 128, "height": 128, "fps": FPS, "camera": "follow", "shadows": False, "floor": True}
LABELS = ["zqlabel exhausted (tau_min 0.37)", "zqlabel exhausted (tau_min 0.91)", "zqlabel energetic (tau_min 0.37)",
          "zqlabel energetic (tau_min 0.91)", "zqlabel source walk"]
METHODS = ["zqmethodalpha", "zqmethodbeta", "zqmethodsource"]
JOB = """
name: zqjobname
tasks:
  - {id: zqtask-src, kind: import, source: m.bvh, prompt: a person walks, method: zqmethodsource, label: "zqlabel source walk"}
  - {id: zqtask-tired-weak, kind: import, source: m.bvh, prompt: a person walks tiredly, method: zqmethodalpha, label: "zqlabel exhausted (tau_min 0.37)", seconds: 7.25}
  - {id: zqtask-tired-strong, kind: import, source: m.bvh, prompt: a person walks tiredly, method: zqmethodbeta, label: "zqlabel exhausted (tau_min 0.91)", seconds: 6.75}
  - {id: zqtask-happy-weak, kind: import, source: m.bvh, prompt: a person walks happily, method: zqmethodalpha, label: "zqlabel energetic (tau_min 0.37)"}
  - {id: zqtask-happy-strong, kind: import, source: m.bvh, prompt: a person walks happily, method: zqmethodbeta, label: "zqlabel energetic (tau_min 0.91)"}
study:
  id: zqstudyident
  title: Which motion fits the text?
  sets: 2
  seed: 4242
  render: {caption: prompt}
  items:
    - {source: zqtask-src, a: zqtask-tired-weak, b: zqtask-tired-strong}
    - {source: zqtask-src, a: zqtask-happy-weak, b: zqtask-happy-strong}
"""
TOKEN = re.compile(r"\b[stc][0-9a-z]{12}\b")


def _motion(path: Path, scale: float = 1.0, lift: float = 0.0, speed: float = 110.0, phase: float = 0.0) -> Path:
    from devkit import synthetic as syn

    d = syn.walk(n_frames=N, fps=FPS, speed=speed, phase=phase)
    pos = d["positions"] * scale
    pos[..., 1] += lift
    roles = {"left_ankle": "LeftFoot", "left_toe": "LeftToeBase", "right_ankle": "RightFoot",
             "right_toe": "RightToeBase"}
    np.savez(path, positions=pos.astype(np.float32), parents=np.asarray(d["parents"]), fps=np.float64(FPS),
             contacts=d["contacts"], joint_names=np.array(d["joint_names"]), roles=np.array(json.dumps(roles)))
    return path


@pytest.fixture(scope="module")
def world(tmp_path_factory, gl):
    root = tmp_path_factory.mktemp("blind")
    (root / "m.bvh").write_text("HIERARCHY\n")
    job = parse_job(JOB, root / "zq.yaml")
    shapes = {"zqtask-src": (1.0, 110.0, 0.0), "zqtask-tired-weak": (1.0, 70.0, 0.3),
              "zqtask-tired-strong": (0.62, 50.0, 0.6), "zqtask-happy-weak": (1.0, 150.0, 0.9),
              "zqtask-happy-strong": (0.8, 180.0, 1.2)}
    motions = {tid: _motion(root / f"{tid}.npz", scale=sc, speed=sp, phase=ph) for tid, (sc, sp, ph) in shapes.items()}
    study = job.studies[0]
    spec = S.study_render_spec(SPEC, study.render)
    pkg1 = S.build_study(study, motions, root / "one", render=spec, secret=b"\x01" * 32)
    pkg2 = S.build_study(study, motions, root / "two", render=spec, secret=b"\x02" * 32)
    return job, motions, spec, pkg1, pkg2


def _frames(path: Path) -> np.ndarray:
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return np.stack([np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in gen]).astype(np.int16)


def _probe(path: Path) -> str:
    """Container and stream metadata as ffmpeg prints it (imageio-ffmpeg ships ffmpeg, not ffprobe)."""
    import shutil

    import imageio_ffmpeg

    ffprobe = shutil.which("ffprobe")
    if ffprobe:
        r = subprocess.run([ffprobe, "-v", "error", "-show_format", "-show_streams", str(path)],
                           capture_output=True, text=True)
        return r.stdout
    r = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)], capture_output=True,
                       text=True)
    return r.stderr


def _forbidden(job) -> set[str]:
    words = {"zqjobname", "zqstudyident", "zq.yaml", "4242", "tau_min", "0.37", "0.91", "7.25", "6.75",
             "attention", "frozen", "obvious", "repeat_of", "expected", "method"}
    words |= set(LABELS) | set(METHODS) | set(job.tasks) | {"zqlabel", "zqtask"}
    return {w.lower() for w in words}


def test_participant_folder_has_no_label_method_task_or_parameter_in_any_byte(world):
    job, _, _, pkg1, pkg2 = world
    bad = _forbidden(job)
    for pkg in (pkg1, pkg2):
        key = json.loads(pkg.key_path.read_text())
        files = [p for p in pkg.participant_dir.rglob("*") if p.is_file()]
        assert len([p for p in files if p.suffix == ".mp4"]) >= 6
        for p in files:
            rel = p.relative_to(pkg.participant_dir).as_posix().lower()
            blob = p.read_bytes().lower()
            for w in bad | {key["secret"]}:
                assert w not in rel, (w, rel)
                assert w.encode() not in blob, f"{w!r} in {rel}"
            if p.suffix == ".mp4":
                meta = _probe(p).lower()
                for w in bad:
                    assert w not in meta, (w, rel)
                tags = dict(re.findall(r"^\s+(\w+)\s*: (.*)$", meta, re.M))  # ffmpeg -i: 'key : value'
                tags |= dict(re.findall(r"^tag:(\w+)=(.*)$", meta, re.M))      # ffprobe: TAG:key=value
                assert set(tags) <= {"major_brand", "minor_version", "compatible_brands", "handler_name",
                                     "vendor_id", "language", "duration"}, tags
                assert tags.get("handler_name", "videohandler").strip() == "videohandler"


def _clean_render(motion: Path, spec: dict) -> np.ndarray:
    clean = S.MotionPanel(motion, spec, None)   # the study's settings, no text at all
    try:
        return np.stack([clean._fs.frame(k, text=False) for k in range(clean.n_frames)]).astype(np.int16)
    finally:
        clean.close()


def _block_diff(panel: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Mean grey-level difference per 8x8 px block and frame (chroma is subsampled by H.264, and
    text is dense, so blocks catch any caption, label or counter but not codec noise on sticks)."""
    d = np.abs(panel.mean(axis=-1) - ref.mean(axis=-1))
    n, h, w = d.shape
    return d.reshape(n, h // 8, 8, w // 8, 8).mean(axis=(2, 4))


def test_clip_pixels_equal_an_overlay_free_render_except_the_studys_own_caption(world):
    """Left and right panels = the same motions rendered without any text, except the caption box
    (the item's prompt, the study's own text), which is the same on both sides; the source clip
    (no source prompt) has no text at all: no label band, no frame counter."""
    job, motions, spec, pkg1, _ = world
    key = json.loads(pkg1.key_path.read_text())
    H, W = spec["height"], spec["width"]
    for t in (t for s in key["sets"] for t in s["trials"] if t["kind"] in ("item", "repeat")):
        clip = _frames(pkg1.participant_dir / t["clip"])
        assert clip.shape[1] > H and clip.shape[2] == 2 * W + S.GAP_PX  # panels + the A/B strip
        masks = []
        prompt = next(i for i in key["items"] if i["item"] == t["item"])["prompt"]
        for side, x0 in (("left", 0), ("right", W + S.GAP_PX)):
            ref = _clean_render(motions[t[side]["task"]], spec)
            assert len(clip) >= len(ref)
            ref = np.concatenate([ref, np.repeat(ref[-1:], len(clip) - len(ref), axis=0)])  # holds its last pose
            b = _block_diff(clip[:, :H, x0:x0 + W], ref)
            # Where the study's caption (the item's prompt) goes: the blocks a captioned render changes.
            cap = S.MotionPanel(motions[t[side]["task"]], spec, prompt)
            try:
                box = np.abs(cap.frame(0).astype(int) - cap._fs.frame(0, text=False)).max(axis=-1) > 0
            finally:
                cap.close()
            box = box.reshape(H // 8, 8, W // 8, 8).any(axis=(1, 3))
            assert box.any() and box[: H // 16].any() and not box[H // 16:].any()  # top half only
            assert b[:, ~box].max() < 12, (side, b[:, ~box].max())  # nothing drawn anywhere else
            assert b[:, box].mean() > 8, side                          # the caption is there
            masks.append(box)
        assert (masks[0] == masks[1]).all()  # the same overlay, in the same place, on both sides
        src = _frames(pkg1.participant_dir / t["source_clip"])
        b = _block_diff(src, _clean_render(motions["zqtask-src"], spec))
        assert src.shape[1:3] == (H, W) and b.max() < 12, b.max()


def test_task_renders_with_labels_would_have_been_caught(world):
    """The check above has teeth: a render with the task's label and the frame counter differs."""
    import renderer

    job, motions, spec, _, _ = world
    from flowcore.batch.character import motion_file_arrays

    a = motion_file_arrays(motions["zqtask-tired-weak"])
    ch = renderer.Character(positions=a["positions"], parents=a["parents"], fps=FPS, label=LABELS[0])
    s = renderer.RenderSettings(width=128, height=128, fps=FPS, shadows=False, floor_y=0.0, checker_size=S.CHECKER_CM)
    with renderer.FrameStream(renderer.Scene([ch]), s) as fs:
        d = np.abs(fs.frame(3).astype(int) - fs.frame(3, text=False).astype(int)).max(axis=-1)
    assert d[-128 // 5:].mean() > 5 and d[:128 // 5, 96:].mean() > 5  # label band and frame counter


def _canonical_view(pkg) -> tuple[dict, list]:
    """What a participant can read, with every random token replaced by its first-seen order."""
    names: dict[str, str] = {}

    def sub(text: str) -> str:
        return TOKEN.sub(lambda m: names.setdefault(m.group(0), f"<{m.group(0)[0]}{len(names)}>"), text)

    pages = {}
    for p in sorted(pkg.participant_dir.rglob("*")):
        if p.is_file() and p.suffix != ".mp4":
            pages[sub(p.relative_to(pkg.participant_dir).as_posix())] = sub(p.read_text())
    clips = sorted(p.stat().st_size > 0 for p in (pkg.participant_dir / "clips").iterdir())
    return pages, clips


def _sides(pkg) -> list:
    key = json.loads(pkg.key_path.read_text())
    return [(t["item"], t["kind"], t["left"]["task"]) for s in key["sets"] for t in s["trials"]]


def test_two_secrets_differ_in_sides_and_order_only(world):
    _, _, _, pkg1, pkg2 = world
    assert _sides(pkg1) != _sides(pkg2)
    v1, v2 = _canonical_view(pkg1), _canonical_view(pkg2)
    assert set(v1[0]) == set(v2[0]) and v1[1] == v2[1]
    for name in v1[0]:
        if not name.startswith("set-"):
            assert v1[0][name] == v2[0][name], name  # index, assets: identical
            continue
        d1 = json.loads(v1[0][name].split('id="survey-data">', 1)[1].split("</script>", 1)[0])
        d2 = json.loads(v2[0][name].split('id="survey-data">', 1)[1].split("</script>", 1)[0])
        # Same criteria, same number of trials, same fields, same texts: only the order, the sides and
        # which pair the attention checks reuse (all from the secret) and the random tokens differ.
        assert d1["criteria"] == d2["criteria"] and len(d1["trials"]) == len(d2["trials"])
        assert [sorted(t) for t in d1["trials"]] == [sorted(t) for t in d2["trials"]]
        texts = lambda d: {(t["prompt"], t["source_prompt"]) for t in d["trials"]}  # noqa: E731
        assert texts(d1) == texts(d2)
        assert all((t["source"] is None) == (u["source"] is None) for t, u in zip(d1["trials"], d2["trials"]))
        html1 = v1[0][name].split('id="survey-data">', 1)[0]
        html2 = v2[0][name].split('id="survey-data">', 1)[0]
        assert html1 == html2


def test_same_secret_same_plan_fresh_tokens_identical_clips(world, tmp_path):
    job, motions, spec, pkg1, _ = world
    study = job.studies[0]
    again = S.build_study(study, motions, tmp_path / "again", render=spec, secret=b"\x01" * 32)
    assert _sides(again) == _sides(pkg1)
    k1, k2 = json.loads(pkg1.key_path.read_text()), json.loads(again.key_path.read_text())
    assert k1["token"] != k2["token"]  # tokens are random, not derived from the secret
    assert {t["trial"] for s in k1["sets"] for t in s["trials"]}.isdisjoint(
        {t["trial"] for s in k2["sets"] for t in s["trials"]})
    def by_spec(pkg, key):
        out = {}
        for c in key["tokens"]["specs"]:
            blobs = {(pkg.participant_dir / "clips" / n).read_bytes() for n in c["clips"]}
            assert len(blobs) == 1  # one file per trial, copies of one render
            out[json.dumps(c["spec"])] = blobs.pop()
        return out

    assert by_spec(pkg1, k1) == by_spec(again, k2)  # clip bytes carry nothing of the tokens or the build
    # A rebuild without a secret reuses the key's secret and tokens: the same package.
    re = S.build_study(study, motions, tmp_path / "again", render=spec)
    k3 = json.loads(re.key_path.read_text())
    assert k3["secret"] == k2["secret"] and k3["sets"] == k2["sets"] and k3["token"] == k2["token"]


class _Flat:
    n_frames = 4

    def frame(self, k):
        return np.full((32, 32, 3), 128, np.uint8)

    def close(self):
        pass


def test_sides_come_from_the_secret_not_the_seed_and_one_item_sets_vary(tmp_path):
    (tmp_path / "m.bvh").write_text("HIERARCHY\n")
    text = JOB.replace("  render: {caption: prompt}\n", "  items_per_set: 1\n")
    study = parse_job(text, tmp_path / "zq.yaml").studies[0]
    lefts = []
    for k in range(12):
        pkg = S.build_study(study, {}, tmp_path / f"b{k}", panels=lambda *a: _Flat())
        key = json.loads(pkg.key_path.read_text())
        for s in key["sets"]:
            items = [t for t in s["trials"] if t["kind"] == "item"]
            assert len(items) == 1
            it = next(i for i in key["items"] if i["item"] == items[0]["item"])
            lefts.append(items[0]["left"]["task"] == it["a"])
        assert len(key["secret"]) == 64 and key["seed"] == 4242
    # Same job seed every time, yet `a` is on the left in some builds and on the right in others.
    assert 0 < sum(lefts) < len(lefts)
