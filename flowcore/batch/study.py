"""A/B user studies (paper Sec. Perceptual Evaluation): participant packages and their analysis.

Packaging (`build_study`) turns a job's `study:` section plus the motions of its tasks into

- `participant/`: one survey page per set (`set-1.html`, ...), an index to pick the set, and the
  side-by-side clips (`clips/<random>.mp4`). The clips are rendered from the motions with the
  study's own render spec (`study.render`, inheriting the job's `defaults.render`), never reused
  from the task videos: no label, task id, method, parameter or frame counter is drawn, both sides
  of a pair use exactly the same settings (one colour, one fixed floor tile size) and run for the
  same length (a shorter motion holds its last pose); the only text drawn in the frames is what
  the study settings name (`caption: prompt` draws the item's target prompt on both sides) and
  the A/B letters in a strip under the panels. Each set also holds two attention checks: one pair
  shown again later with the sides swapped (the answers must agree), and an obvious pair (a clip
  against its own frozen first frame: the moving one must win).
  The page records answers with the participant id and offers them as JSON and CSV downloads
  (Blob + download link, works offline from file://).
- `private/key.json`: what every trial showed (item, methods and tasks on each side) and the
  study's secret. Keep it away from participants.

Blinding: trial order, sides and which trials are attention checks come from a 256-bit secret
(`secrets.token_bytes`) that is written only to `private/key.json`; a rebuild reuses it (and the
recorded tokens), so a package can be rebuilt identically. Every token a participant sees (the
study token, trial ids, clip file names) is drawn from `secrets` on its own, independent of the
secret, so nothing in the participant folder lets anyone recompute the sides (the job's `seed:`
is recorded in the key but plays no part in the plan).

Analysis (`analyze`) reads response files (JSON or CSV, as downloaded) and the key, drops
participants who fail an attention check, and reports per criterion (and per item) the share of
judgments preferring each method with 95% Wilson intervals and a two-sided exact binomial test
against 50% (scipy.stats.binomtest). Judgments are counted as independent trials, as is usual for
such studies; the results page says so.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import random
import re
import secrets
import shutil
import tempfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Mapping, Protocol, Sequence

import numpy as np

from flowcore.base.atomic import atomic_output, atomic_write_bytes, atomic_write_text
from flowcore.base.errors import InputError
if TYPE_CHECKING:  # the server imports this module and needs no job-file machinery
    from flowcore.batch.jobs import PlannedItem, PlannedStudy

KEY_FORMAT = "flowreel-study-key"
RESPONSE_FORMAT = "flowreel-study-response"
CSV_FIELDS = ("study", "set", "participant", "trial", "criterion", "choice", "time_ms")
GAP_PX = 8
FONT_CANDIDATES = ("/usr/share/fonts/truetype/dejavu/DejaVuSans-Bold.ttf",
                   "/usr/share/fonts/TTF/DejaVuSans-Bold.ttf")
#: Render settings of study clips when neither `study.render` nor the job's defaults give them.
STUDY_RENDER = {"width": 384, "height": 384, "fps": 30.0, "camera": "follow", "shadows": True, "floor": True,
                "caption": "none", "badges": True}
CHECKER_CM = 50.0  # one floor tile size for every clip (the default scales with the figure)
TOKEN_ALPHABET = "0123456789abcdefghijklmnopqrstuvwxyz"
#: CSP of study pages: as renderer.report.CSP, but the pages may post answers to the server that
#: hosts them (`flowreel study serve`) and submit MTurk's completion form; nothing else is loaded.
STUDY_CSP = ("default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
             "img-src 'self' data: blob:; media-src 'self' data: blob:; font-src 'self' data:; "
             "connect-src 'self'; object-src 'none'; base-uri 'none'; "
             "form-action https://www.mturk.com https://workersandbox.mturk.com")
PAGE_ASSETS = ("report.css", "survey.js", "study_entry.js")


def study_render_spec(job_render: Mapping[str, Any] | None, study_render: Mapping[str, Any] | None) -> dict:
    """The study's clip render spec: STUDY_RENDER <- the job's defaults.render <- study.render."""
    out = dict(STUDY_RENDER)
    # `caption` and `badges` are study keys: the job's `caption` (prompt | label | none) styles task videos.
    out.update({k: v for k, v in (job_render or {}).items()
                if k in STUDY_RENDER and k not in ("caption", "badges") and v is not None})
    out.update({k: v for k, v in (study_render or {}).items() if k in STUDY_RENDER and v is not None})
    return out


# --------------------------------------------------------------------------------------------------
# Video: render panels from motions, compose side by side, encode (imageio-ffmpeg's ffmpeg, libx264)
# --------------------------------------------------------------------------------------------------

class Panel(Protocol):
    """Frames of one side of a clip: n_frames, frame(k) -> [H, W, 3] uint8, close()."""

    n_frames: int

    def frame(self, k: int) -> np.ndarray: ...

    def close(self) -> None: ...


PanelFactory = Callable[[str, Mapping[str, Any], "str | None"], Panel]


class MotionPanel:
    """A task's motion rendered with the study spec: one colour, no label, no frame counter,
    floor at y = 0 with a fixed tile size, an optional caption (the study's own text)."""

    def __init__(self, motion: str | Path, spec: Mapping[str, Any], caption: str | None = None):
        import renderer
        from flowcore.batch.character import character_from_arrays, motion_file_arrays

        path = Path(motion)
        if not path.is_file():
            raise InputError("motion not found (run the job's tasks first)", path)
        char = character_from_arrays(motion_file_arrays(path), label="", color=(0.22, 0.47, 0.85))
        settings = renderer.RenderSettings(
            width=int(spec["width"]), height=int(spec["height"]), fps=float(spec.get("fps") or 30.0),
            camera=spec["camera"], shadows=bool(spec["shadows"]), floor=bool(spec["floor"]), floor_y=0.0,
            checker_size=CHECKER_CM, show_labels=False, show_frame_counter=False, caption=caption or None)
        self._fs = renderer.FrameStream(renderer.Scene([char], caption=caption or None), settings)
        self.n_frames = self._fs.n_frames

    def frame(self, k: int) -> np.ndarray:
        return self._fs.frame(k)

    def close(self) -> None:
        self._fs.close()


def _font(size: int):
    from PIL import ImageFont

    for p in FONT_CANDIDATES:
        if os.path.exists(p):
            return ImageFont.truetype(p, size)
    return ImageFont.load_default(size=size)


def _badge_strip(letters: Sequence[str], widths: Sequence[int], height: int) -> np.ndarray:
    """A white strip under the panels with one large dark letter centred under each panel."""
    from PIL import Image, ImageDraw

    total = sum(widths) + GAP_PX * (len(widths) - 1)
    im = Image.new("RGB", (total, height), (255, 255, 255))
    d = ImageDraw.Draw(im)
    font = _font(max(10, int(height * 0.72)))
    x = 0
    for letter, w in zip(letters, widths):
        box = d.textbbox((0, 0), letter, font=font)
        tw, th = box[2] - box[0], box[3] - box[1]
        d.text((x + (w - tw) // 2 - box[0], (height - th) // 2 - box[1]), letter, font=font, fill=(20, 24, 32))
        x += w + GAP_PX
    return np.asarray(im)


def _writer(path: Path, size: tuple[int, int], fps: float, crf: int = 20):
    import imageio_ffmpeg

    from renderer.settings import H264_PRESET, H264_TUNE

    tune = ["-tune", H264_TUNE] if H264_TUNE else []
    w = imageio_ffmpeg.write_frames(
        str(path), size, fps=fps, codec="libx264", pix_fmt_out="yuv420p", macro_block_size=2,
        ffmpeg_log_level="error",
        output_params=["-crf", str(crf), "-preset", H264_PRESET, *tune, "-movflags", "+faststart",
                       "-map_metadata", "-1", "-map_chapters", "-1", "-fflags", "+bitexact",
                       "-flags:v", "+bitexact", "-metadata", "encoder=", "-metadata:s:v", "encoder=",
                       "-metadata:s:v", "handler_name="])
    w.send(None)
    return w


def compose_clip(out: str | Path, panels: Sequence[tuple[Panel, bool]], fps: float,
                 badges: Sequence[str] | None = None) -> Path:
    """Write `panels` side by side into one H.264 MP4 (atomic, no metadata).

    panels = [(panel, freeze)]: a frozen panel shows its first frame throughout. All panels must
    have the same frame size. The clip runs as long as the longest moving panel; shorter ones hold
    their last frame. A white gap of GAP_PX separates panels; `badges` (e.g. "A", "B") are drawn
    in a strip under them, never over the motion.
    """
    out = Path(out)
    first = [p.frame(0) for p, _ in panels]
    h, w0 = first[0].shape[:2]
    if any(f.shape != first[0].shape for f in first):
        raise InputError("study clip panels must have one frame size")
    n_out = max((p.n_frames for p, fr in panels if not fr), default=1)
    widths = [f.shape[1] for f in first]
    width = sum(widths) + GAP_PX * (len(panels) - 1)
    strip = _badge_strip(badges, widths, max(20, int(round(0.11 * h)) // 2 * 2)) if badges else None
    height = h + (strip.shape[0] if strip is not None else 0)
    writer = None
    with atomic_output(out, ".mp4") as tmp:
        try:
            writer = _writer(tmp, (width, height), fps)
            canvas = np.full((height, width, 3), 255, np.uint8)
            if strip is not None:
                canvas[h:] = strip
            for k in range(n_out):
                x = 0
                for (p, freeze), f0 in zip(panels, first):
                    img = f0 if (freeze or k == 0) else p.frame(min(k, p.n_frames - 1))
                    canvas[:h, x:x + img.shape[1]] = img
                    x += img.shape[1] + GAP_PX
                writer.send(np.ascontiguousarray(canvas))
            writer.close()
            writer = None
        finally:
            if writer is not None:
                try:
                    writer.close()
                except Exception:  # noqa: BLE001
                    pass
    return out


def build_job_studies(job: Any, layout: Any, motion_files: Mapping[str, Mapping[str, str]], render_code: str,
                      progress: bool = False) -> None:
    """Build each of a job's studies (flowcore.batch.runner) unless its inputs are unchanged since
    the last build: the study, its render spec, the sha256 of its motions (`motion_files`: task id ->
    {file name: sha256} of the run's records), this module and its templates, and the render code.
    `layout`: flowcore.batch.layout.Layout."""
    import sys

    from flowcore.base.atomic import atomic_write_json
    from flowcore.batch.planning import canonical, sha256_bytes, tree_hash

    from renderer.report import TEMPLATE_DIR

    study_code = tree_hash(Path(__file__).resolve().parent, ["study.py"]) + tree_hash(
        TEMPLATE_DIR, ["study_*.html", "assets/survey.js", "assets/study_entry.js"])
    for s in job.studies:
        tids = sorted({t for it in s.items for t in (it.a, it.b, it.source) if t})
        bad = [t for t in tids if "motion.npz" not in motion_files[t]]
        if bad:
            print(f"flowreel run: study {s.id} not built: no motion for {', '.join(bad)}", file=sys.stderr)
            continue
        # Study clips are rendered from the motions with the study's own spec (never the task videos).
        spec = study_render_spec(job.defaults.render.model_dump(), s.render)
        platform = study_platform(job, s)
        key = sha256_bytes(canonical([s.to_dict(), spec, [motion_files[t]["motion.npz"] for t in tids],
                                      study_code, render_code, platform]))
        d = layout.study_dir(s.id)
        stamp = d / "private" / "build.json"
        try:
            if json.loads(stamp.read_text()).get("key") == key and (d / "participant" / "index.html").is_file():
                continue
        except (OSError, ValueError):
            pass
        build_study(s, {t: layout.motion_npz(t) for t in tids}, d, render=spec, progress=progress,
                    platform=platform)
        atomic_write_json(stamp, {"key": key}, ensure_ascii=True, allow_nan=True)


# --------------------------------------------------------------------------------------------------
# Packaging
# --------------------------------------------------------------------------------------------------

@dataclass
class StudyPackage:
    participant_dir: Path
    private_dir: Path
    key_path: Path
    pages: list[Path]
    trials_per_set: list[int]


def _token(prefix: str, used: set[str]) -> str:
    """A participant-visible token: random (secrets), independent of the study secret."""
    while True:
        t = prefix + "".join(secrets.choice(TOKEN_ALPHABET) for _ in range(12))
        if t not in used:
            used.add(t)
            return t


def plan_rng(secret: bytes) -> random.Random:
    """The generator of trial order, sides and attention checks: seeded by the secret only."""
    return random.Random(hashlib.sha256(b"flowreel-study-plan\0" + secret).digest())


def _check_no_method_names(study: PlannedStudy) -> None:
    """Participant-visible text must not name a method (whole words, any case)."""
    methods = sorted({m for it in study.items for m in (it.method_a, it.method_b)})
    texts = [("title", study.title), ("instructions", study.instructions or "")]
    for c in study.criteria:
        texts += [(f"criterion {c.id}", c.label), (f"criterion {c.id}", c.question)]
    for k, it in enumerate(study.items):
        texts += [(f"item {k} prompt", it.prompt or ""), (f"item {k} source prompt", it.source_prompt or "")]
    for m in methods:
        pat = re.compile(rf"(?<![A-Za-z0-9]){re.escape(m)}(?![A-Za-z0-9])", re.I)
        for where, text in texts:
            if pat.search(text):
                raise InputError(f"study '{study.id}': the {where} names the method '{m}'; participants "
                                 "would see it. Reword it or rename the method.")


def _balanced_sides(n: int, rng: random.Random) -> list[bool]:
    """n booleans, half True; an odd one out is a coin flip (so one item is not always `a` left)."""
    lefts = [j % 2 == 0 for j in range(n - n % 2)]
    if n % 2:
        lefts.append(rng.random() < 0.5)
    rng.shuffle(lefts)
    return lefts


def _plan_sets(study: PlannedStudy, rng: random.Random) -> list[list[dict]]:
    """Per set, the ordered trials as dicts: kind item/repeat/obvious, item index, a_left, ..."""
    n = len(study.items)
    k = study.items_per_set or n
    base = list(range(n))
    rng.shuffle(base)
    sets = []
    for s in range(study.sets):
        chosen = [base[(s * k + j) % n] for j in range(k)] if k < n else list(range(n))
        rng.shuffle(chosen)
        lefts = _balanced_sides(len(chosen), rng)
        trials = [{"kind": "item", "item": i, "a_left": left} for i, left in zip(chosen, lefts)]
        if study.attention_repeat and len(trials) >= 2:
            src = rng.randrange(0, max(1, len(trials) // 2))
            orig = trials[src]
            lo = min(len(trials), src + 2)
            pos = rng.randint(lo, len(trials))
            trials.insert(pos, {"kind": "repeat", "item": orig["item"], "a_left": not orig["a_left"],
                                "of": src})
            # indices after `pos` shift; `of` refers to the original position (< pos), unchanged
        if study.attention_obvious:
            item = rng.choice(chosen)
            pos = rng.randint(1, len(trials)) if len(trials) > 1 else len(trials)
            trials.insert(pos, {"kind": "obvious", "item": item, "real_left": rng.random() < 0.5})
            for t in trials:
                if t["kind"] == "repeat" and t["of"] >= pos:
                    t["of"] += 1
        sets.append(trials)
    return sets


def study_platform(job: Any, study: PlannedStudy) -> dict | None:
    """The study's `platform:` entry (recruitment; read by `flowreel study serve` from the key), if
    the job has one: from the planned study when it carries it, else from the job file."""
    p = getattr(study, "platform", None)
    if p is not None:
        return p if isinstance(p, dict) else p.model_dump()
    from flowcore.batch.study_server_platforms import job_study_platforms

    return job_study_platforms(job.file).get(study.id) if getattr(job, "file", None) else None


def _previous_key(out_dir: Path, study: PlannedStudy) -> dict | None:
    with_key = out_dir / "private" / "key.json"
    try:
        key = json.loads(with_key.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(key, dict) or key.get("format") != KEY_FORMAT or key.get("study") != study.id:
        return None
    return key if isinstance(key.get("secret"), str) else None


def build_study(study: PlannedStudy, motions: Mapping[str, str | Path], out_dir: str | Path,
                render: Mapping[str, Any] | None = None, secret: bytes | None = None,
                progress: bool = False, panels: PanelFactory | None = None,
                platform: Mapping[str, Any] | None = None) -> StudyPackage:
    """Build the participant folder and the private key for one study.

    `motions` maps task ids to their motion files (.npz as the runner writes them); the clips are
    rendered from them with `render` (see `study_render_spec`; default STUDY_RENDER). `secret`
    (bytes) fixes the plan; None reuses the one in an existing `private/key.json` of the same
    study (with its tokens, so the rebuilt package is the same), else draws a new one with
    `secrets.token_bytes(32)`. `panels(task, spec, caption)` replaces the motion renderer (tests).
    `platform`: the study's recruitment entry (`study_platform`), recorded in the key for the server.
    The participant folder is written to a temporary folder and swapped in whole, so a half-built
    package is never left in place.
    """
    from renderer import report  # pages only (no GL); allowed by docs/ARCHITECTURE.md

    _check_no_method_names(study)
    out_dir = Path(out_dir)
    spec = study_render_spec(None, render)
    make_panel = panels or (lambda task, sp, caption: MotionPanel(motions[task], sp, caption))
    needed = {t for it in study.items for t in (it.a, it.b, it.source) if t}
    if panels is None:
        missing = sorted(t for t in needed if t not in motions or not Path(motions[t]).is_file())
        if missing:
            raise InputError(f"study '{study.id}': no motion for task(s) {', '.join(missing)} (run them first)")
    prev = _previous_key(out_dir, study) if secret is None else None
    if secret is None:
        secret = bytes.fromhex(prev["secret"]) if prev else secrets.token_bytes(32)
    rng = plan_rng(secret)
    sets = _plan_sets(study, rng)
    caption_mode = spec.get("caption", "none")

    # Tokens: reused from the previous key when it planned the same trials, else fresh.
    old_tokens = (prev or {}).get("tokens") or {}
    shape = [len(t) for t in sets]
    reuse = bool(old_tokens) and old_tokens.get("shape") == shape
    used: set[str] = set()
    token = old_tokens["study"] if reuse else _token("s", used)
    used.add(token)
    old_clips = list(old_tokens.get("clips", [])) if reuse else []  # clip names in the order drawn
    used |= set(old_clips)

    out_dir.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=".participant.", dir=out_dir))
    try:
        clips_dir = work / "clips"
        clips_dir.mkdir()
        # Every trial gets clip files of its own (identical specs are rendered once and copied), so
        # the number of files never depends on the sides or on which items share a set.
        jobs: dict[tuple, list[str]] = {}  # clip spec -> file names
        names: list[str] = []

        def clip_for(cspec: tuple) -> str:
            name = old_clips[len(names)] if len(names) < len(old_clips) else _token("c", used) + ".mp4"
            names.append(name)
            jobs.setdefault(cspec, []).append(name)
            return "clips/" + name

        key_sets = []
        page_sets = []
        for s, trials in enumerate(sets):
            key_trials, page_trials = [], []
            if reuse:
                ids = list(old_tokens["trials"][s])
                used.update(ids)
            else:
                ids = [_token("t", used) for _ in trials]
            for j, t in enumerate(trials):
                it: PlannedItem = study.items[t["item"]]
                src_clip = clip_for(("source", it.source, it.source_prompt or "")) if it.source else None
                if t["kind"] == "obvious":
                    real_left = t["real_left"]
                    clip = clip_for(("obvious", t["item"], real_left))
                    left = {"method": "attention:real" if real_left else "attention:frozen", "task": it.a}
                    right = {"method": "attention:frozen" if real_left else "attention:real", "task": it.a}
                    extra = {"expected": "A" if real_left else "B"}
                else:
                    a_left = t["a_left"]
                    clip = clip_for(("pair", t["item"], a_left))
                    sa = {"method": it.method_a, "task": it.a}
                    sb = {"method": it.method_b, "task": it.b}
                    left, right = (sa, sb) if a_left else (sb, sa)
                    extra = {"repeat_of": ids[t["of"]]} if t["kind"] == "repeat" else {}
                key_trials.append({"trial": ids[j], "kind": t["kind"], "item": f"i{t['item'] + 1:02d}",
                                   "left": left, "right": right, "clip": clip, "source_clip": src_clip, **extra})
                page_trials.append({"id": ids[j], "clip": clip, "source": src_clip,
                                    "prompt": it.prompt, "source_prompt": it.source_prompt})
            key_sets.append({"set": s + 1, "trials": key_trials})
            page_sets.append(page_trials)

        # Render and encode the clips (each spec once), in a fixed order (not the token order).
        specs = sorted(jobs.items(), key=lambda kv: json.dumps(list(kv[0])))
        it_specs: Iterable = specs
        if progress:
            from tqdm import tqdm

            it_specs = tqdm(specs, desc=f"study {study.id}: clips", unit="clip")
        fps = float(spec.get("fps") or 30.0)
        badges = ["A", "B"] if spec.get("badges", True) else None
        for cspec, copies in it_specs:
            out = clips_dir / copies[0]
            if cspec[0] == "source":
                _, task, sprompt = cspec
                cap = sprompt if caption_mode == "prompt" and sprompt else None
                sides = [(make_panel(task, spec, cap), False)]
                letters = None
            else:
                it = study.items[cspec[1]]
                cap = it.prompt if caption_mode == "prompt" and it.prompt else None
                if cspec[0] == "obvious":
                    real_left = cspec[2]
                    sides = [(make_panel(it.a, spec, cap), not real_left), (make_panel(it.a, spec, cap), real_left)]
                else:
                    first, second = (it.a, it.b) if cspec[2] else (it.b, it.a)
                    sides = [(make_panel(first, spec, cap), False), (make_panel(second, spec, cap), False)]
                letters = badges
            try:
                compose_clip(out, sides, fps, letters)
            finally:
                for p, _ in sides:
                    p.close()
            for other in copies[1:]:
                shutil.copyfile(out, clips_dir / other)

        # Pages.
        report.copy_assets(work / "assets", PAGE_ASSETS)
        env = report.make_environment()
        criteria = [{"id": c.id, "label": c.label, "question": c.question} for c in study.criteria]
        pages = []
        for s, trials in enumerate(page_sets):
            data = {"format": RESPONSE_FORMAT, "version": 1, "study": token, "set": s + 1,
                    "criteria": criteria, "trials": trials}
            page = work / f"set-{s + 1}.html"
            report.render_template("study_survey.html", {
                "title": study.title, "instructions": study.instructions, "set": s + 1, "sets": study.sets,
                "data": data, "assets": "assets", "criteria": criteria, "n_trials": len(trials),
                "CSP": STUDY_CSP}, page, env)
            pages.append(page)
        report.render_template("study_index.html", {
            "title": study.title, "instructions": study.instructions, "sets": list(range(1, study.sets + 1)),
            "assets": "assets", "CSP": STUDY_CSP, "study_token": token}, work / "index.html", env)

        # Swap the new participant folder in.
        participant = out_dir / "participant"
        if participant.exists():
            shutil.rmtree(participant)
        os.replace(work, participant)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise

    private = out_dir / "private"
    private.mkdir(exist_ok=True)
    key = {
        "format": KEY_FORMAT, "version": 2, "study": study.id, "token": token, "title": study.title,
        "secret": secret.hex(), "seed": study.seed,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "render": spec, "criteria": criteria,
        "attention": {"repeat": study.attention_repeat, "obvious": study.attention_obvious,
                      "criteria": study.attention_criteria},
        "items": [{"item": f"i{k + 1:02d}", "a": it.a, "b": it.b, "method_a": it.method_a,
                   "method_b": it.method_b, "source": it.source, "prompt": it.prompt,
                   "source_prompt": it.source_prompt} for k, it in enumerate(study.items)],
        "sets": key_sets,
        "platform": dict(platform) if platform is not None else None,
        "tokens": {"shape": shape, "study": token, "trials": [[t["trial"] for t in s["trials"]] for s in key_sets],
                   "clips": names, "specs": [{"spec": list(k), "clips": v} for k, v in jobs.items()]},
    }
    key_path = private / "key.json"
    atomic_write_text(key_path, json.dumps(key, indent=1))
    atomic_write_text(private / "README.txt",
                             "This folder holds the key of the study (which method is on which side) and\n"
                             "the secret the trial order, sides and attention checks were drawn from.\n"
                             "Do not give it to participants. Analyse responses with:\n"
                             f"  flowreel study analyze responses/*.json --key {key_path} --out results/\n")
    return StudyPackage(participant_dir=out_dir / "participant", private_dir=private, key_path=key_path,
                        pages=[out_dir / "participant" / p.name for p in pages],
                        trials_per_set=[len(t) for t in sets])


# --------------------------------------------------------------------------------------------------
# Responses and analysis
# --------------------------------------------------------------------------------------------------

@dataclass
class Response:
    """One participant's answers: trial id -> {criterion: "A" | "B"}."""

    participant: str
    set: int
    study: str
    answers: dict[str, dict[str, str]]
    file: str


def load_key(path: str | Path) -> dict:
    path = Path(path)
    try:
        key = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read study key: {exc}", path) from None
    if not isinstance(key, dict) or key.get("format") != KEY_FORMAT:
        raise InputError(f"not a flowreel study key (expected format '{KEY_FORMAT}')", path)
    return key


def load_responses(paths: Sequence[str | Path]) -> list[Response]:
    """Read downloaded response files (.json or .csv). A CSV may hold several participants."""
    out: list[Response] = []
    for p in paths:
        p = Path(p)
        try:
            text = p.read_text(encoding="utf-8-sig")
        except OSError as exc:
            raise InputError(f"cannot read responses: {exc.strerror or exc}", p) from None
        if p.suffix.lower() == ".csv" or (not text.lstrip().startswith("{")):
            out.extend(_parse_csv(text, p))
        else:
            out.append(_parse_json(text, p))
    return out


def _parse_json(text: str, path: Path) -> Response:
    try:
        d = json.loads(text)
    except ValueError as exc:
        raise InputError(f"invalid JSON: {exc}", path) from None
    if not isinstance(d, dict) or d.get("format") != RESPONSE_FORMAT:
        raise InputError(f"not a flowreel study response (expected format '{RESPONSE_FORMAT}')", path)
    answers: dict[str, dict[str, str]] = {}
    for k, a in enumerate(d.get("answers") or []):
        if not isinstance(a, dict) or not {"trial", "criterion", "choice"} <= set(a):
            raise InputError(f"answers[{k}]: expected trial, criterion and choice", path)
        answers.setdefault(str(a["trial"]), {})[str(a["criterion"])] = str(a["choice"])
    try:
        s = int(d.get("set"))
    except (TypeError, ValueError):
        raise InputError("missing or invalid 'set'", path) from None
    return Response(str(d.get("participant") or "").strip(), s, str(d.get("study")), answers, str(path))


def _parse_csv(text: str, path: Path) -> list[Response]:
    reader = csv.DictReader(io.StringIO(text))
    if not reader.fieldnames or not set(CSV_FIELDS[:6]) <= set(reader.fieldnames):
        raise InputError(f"CSV header must include {', '.join(CSV_FIELDS[:6])}", path)
    by: dict[tuple, Response] = {}
    for line, row in enumerate(reader, start=2):
        try:
            s = int(row["set"])
        except (TypeError, ValueError):
            raise InputError(f"invalid set {row.get('set')!r}", path, line) from None
        key = (row["participant"].strip(), s, row["study"])
        r = by.setdefault(key, Response(key[0], s, row["study"], {}, str(path)))
        r.answers.setdefault(row["trial"], {})[row["criterion"]] = row["choice"]
    return list(by.values())


def _stats(wins: int, n: int) -> dict:
    """Share, 95% Wilson interval and two-sided exact binomial p-value against 0.5."""
    from scipy.stats import binomtest

    if n == 0:
        return {"n": 0, "wins": 0, "share": None, "ci95": None, "p_value": None}
    r = binomtest(wins, n, 0.5, alternative="two-sided")
    ci = r.proportion_ci(confidence_level=0.95, method="wilson")
    return {"n": n, "wins": wins, "share": wins / n, "ci95": [float(ci.low), float(ci.high)],
            "p_value": float(r.pvalue)}


def key_trials(key: Mapping[str, Any]) -> tuple[dict[str, dict], dict[str, int]]:
    """The key's trials by id, and the set (1-based) of each trial id."""
    trials: dict[str, dict] = {}
    set_of: dict[str, int] = {}
    for s in key["sets"]:
        for t in s["trials"]:
            trials[t["trial"]] = t
            set_of[t["trial"]] = s["set"]
    return trials, set_of


def attention_results(set_trials: Sequence[Mapping], trials: Mapping[str, Mapping],
                      answers: Mapping[str, Mapping[str, str]], criteria: Sequence[str]) -> list[tuple[str, bool, str]]:
    """Each attention check of a set, per checked criterion: (trial id, passed, reason if not).
    Obvious pair: the moving clip must win; repeated pair (sides swapped): the same method must win
    both times. An unanswered check fails."""
    out = []
    for t in set_trials:
        ans = answers.get(t["trial"], {})
        if t["kind"] == "obvious":
            for c in criteria:
                if ans.get(c) is None:
                    out.append((t["trial"], False, f"obvious pair not answered ({c})"))
                else:
                    ok = ans[c] == t["expected"]
                    out.append((t["trial"], ok, "" if ok else f"obvious pair: chose the frozen clip ({c})"))
        elif t["kind"] == "repeat":
            orig = trials[t["repeat_of"]]
            o_ans = answers.get(orig["trial"], {})
            for c in criteria:
                if ans.get(c) is None or o_ans.get(c) is None:
                    out.append((t["trial"], False, f"repeated pair not answered ({c})"))
                    continue
                m1 = (orig["left"] if o_ans[c] == "A" else orig["right"])["method"]
                m2 = (t["left"] if ans[c] == "A" else t["right"])["method"]
                out.append((t["trial"], m1 == m2,
                            "" if m1 == m2 else f"repeated pair (sides swapped) answered inconsistently ({c})"))
    return out


def analyze(responses: Sequence[Response], key: Mapping[str, Any]) -> dict:
    """Attention-check filtering and preference statistics; returns the JSON-able summary."""
    criteria = [c["id"] for c in key["criteria"]]
    att = key.get("attention", {}).get("criteria") or criteria
    trials, set_of = key_trials(key)
    items = {it["item"]: it for it in key["items"]}
    participants = []
    seen: dict[tuple, str] = {}
    included: list[Response] = []
    for r in responses:
        if r.study != key["token"]:
            raise InputError(f"responses belong to another study (token {r.study!r}, key has {key['token']!r})",
                             r.file)
        for tid, ans in r.answers.items():
            if tid not in trials:
                raise InputError(f"trial {tid!r} is not in the key (a response from another study?)", r.file)
            if set_of[tid] != r.set:
                raise InputError(f"trial {tid!r} belongs to set {set_of[tid]}, not set {r.set}", r.file)
            for c, ch in ans.items():
                if c not in criteria:
                    raise InputError(f"unknown criterion {c!r}; the key has {', '.join(criteria)}", r.file)
                if ch not in ("A", "B"):
                    raise InputError(f"choice must be 'A' or 'B', got {ch!r} (trial {tid})", r.file)
        reasons = []
        if not r.participant:
            reasons.append("no participant id")
        ident = (r.participant, r.set)
        if ident in seen:
            reasons.append(f"duplicate submission (first in {seen[ident]})")
        else:
            seen[ident] = r.file
        set_trials = [t for t in trials.values() if set_of[t["trial"]] == r.set]
        checks = attention_results(set_trials, trials, r.answers, att)
        reasons += [why for _, ok, why in checks if not ok]
        answered = sum(1 for t in set_trials if t["kind"] == "item" and r.answers.get(t["trial"]))
        participants.append({"participant": r.participant, "set": r.set, "file": r.file,
                             "answered_items": answered, "included": not reasons, "reasons": reasons,
                             "attention": {"checks": len(checks), "passed": sum(ok for _, ok, _ in checks)}})
        if not reasons:
            included.append(r)

    # Count judgments on regular item trials only.
    pairs: dict[tuple[str, str], dict] = {}
    per_item: dict[str, dict[str, list[int]]] = {}
    for r in included:
        for tid, ans in r.answers.items():
            t = trials[tid]
            if t["kind"] != "item":
                continue
            it = items[t["item"]]
            pair = (it["method_a"], it["method_b"])
            if pair not in pairs and (pair[1], pair[0]) in pairs:
                pair = (pair[1], pair[0])
            counts = pairs.setdefault(pair, {c: [0, 0] for c in criteria})
            ic = per_item.setdefault(t["item"], {c: [0, 0] for c in criteria})
            for c, ch in ans.items():
                chosen = (t["left"] if ch == "A" else t["right"])["method"]
                counts[c][0] += chosen == pair[0]
                counts[c][1] += 1
                ic[c][0] += chosen == it["method_a"]
                ic[c][1] += 1
    comparisons = []
    for (m1, m2), counts in pairs.items():
        per_c = {}
        for c in criteria:
            w, n = counts[c]
            st = _stats(w, n)
            per_c[c] = {"n": n, "wins": {m1: w, m2: n - w},
                        "share": {m1: st["share"], m2: None if st["share"] is None else 1 - st["share"]},
                        "ci95": {m1: st["ci95"], m2: None if st["ci95"] is None else [1 - st["ci95"][1], 1 - st["ci95"][0]]},
                        "p_value": st["p_value"]}
        shares = [per_c[c]["share"][m1] for c in criteria if per_c[c]["share"][m1] is not None]
        comparisons.append({"methods": [m1, m2], "criteria": per_c,
                            "mean_share": {m1: float(np.mean(shares)) if shares else None,
                                           m2: float(1 - np.mean(shares)) if shares else None}})
    item_rows = []
    for iid in sorted(per_item):
        it = items[iid]
        row = {"item": iid, "a": it["a"], "b": it["b"], "methods": [it["method_a"], it["method_b"]],
               "prompt": it.get("prompt"), "criteria": {}}
        for c in criteria:
            w, n = per_item[iid][c]
            st = _stats(w, n)
            row["criteria"][c] = {"n": n, "share_a": st["share"], "ci95_a": st["ci95"], "p_value": st["p_value"]}
        item_rows.append(row)
    return {
        "format": "flowreel-study-summary", "version": 1, "study": key["study"], "title": key.get("title"),
        "criteria": key["criteria"],
        "participants": {"total": len(participants), "included": len(included),
                         "excluded": len(participants) - len(included), "list": participants},
        "comparisons": comparisons, "items": item_rows,
        "method": ("Share of judgments preferring each method on regular trials (attention-check trials "
                   "excluded) of participants who passed every attention check; 95% Wilson score interval; "
                   "two-sided exact binomial test against 50% (scipy.stats.binomtest). Each judgment is "
                   "counted as an independent trial."),
    }


def plot_preferences(summary: Mapping[str, Any], path: str | Path) -> Path:
    """Bar chart like the paper's user-study figure: per criterion and method pair a 100% bar split
    into the share preferring each method, with the 95% Wilson interval and a 50% line."""
    from matplotlib.figure import Figure

    comps = summary["comparisons"]
    crit = summary["criteria"]
    rows = [(cmp, c) for cmp in comps for c in crit]
    fig = Figure(figsize=(7.2, 0.5 + 0.55 * max(1, len(rows))), dpi=130, layout="constrained")
    ax = fig.add_subplot()
    labels = []
    for y, (cmp, c) in enumerate(reversed(rows)):
        m1, m2 = cmp["methods"]
        d = cmp["criteria"][c["id"]]
        share = d["share"][m1]
        labels.append(f"{c['label']}\n{m1} (blue) vs {m2}" if len(comps) > 1 else c["label"])
        if share is None:
            continue
        ax.barh(y, share * 100, color="#2458c6", height=0.62)
        ax.barh(y, (1 - share) * 100, left=share * 100, color="#b9c0cc", height=0.62)
        lo, hi = d["ci95"][m1]
        ax.errorbar(share * 100, y, xerr=[[(share - lo) * 100], [(hi - share) * 100]], fmt="none",
                    ecolor="#111", capsize=3, lw=1)
        # The shares sit inside the bar ends, or just above the bar where the interval reaches them.
        if lo * 100 > 10:
            ax.text(1.5, y, f"{share * 100:.0f}%", va="center", ha="left", color="white", fontsize=8, weight="bold")
        else:
            ax.text(1.5, y + 0.33, f"{share * 100:.0f}%", va="bottom", ha="left", color="#2458c6", fontsize=8,
                    weight="bold")
        if hi * 100 < 90:
            ax.text(98.5, y, f"{(1 - share) * 100:.0f}%", va="center", ha="right", color="#222", fontsize=8)
        else:
            ax.text(98.5, y + 0.33, f"{(1 - share) * 100:.0f}%", va="bottom", ha="right", color="#555", fontsize=8)
    ax.axvline(50, color="#444", ls="--", lw=0.8)
    ax.set_ylim(-0.5, len(rows) - 0.2)  # room above the top bar for a share printed over it
    if len(comps) == 1:
        from matplotlib.patches import Patch

        m1, m2 = comps[0]["methods"]
        ax.legend(handles=[Patch(color="#2458c6", label=f"prefer {m1}"), Patch(color="#b9c0cc", label=f"prefer {m2}")],
                  loc="upper center", bbox_to_anchor=(0.5, -0.28 if len(rows) <= 3 else -0.12), ncol=2,
                  fontsize=8, frameon=False)
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    ax.set_xlim(0, 100)
    ax.set_xlabel("share of judgments (%)")
    n = summary["participants"]["included"]
    ax.set_title(f"Pairwise preference ({n} participant{'s' if n != 1 else ''}; bars: 95% Wilson CI)", fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def write_results(summary: Mapping[str, Any], out_dir: str | Path) -> dict[str, Path]:
    """Write summary.json, preference.png and results.html into `out_dir`."""
    from renderer import report

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"summary": out / "summary.json", "chart": out / "preference.png", "page": out / "results.html"}
    atomic_write_text(paths["summary"], json.dumps(summary, indent=1))
    plot_preferences(summary, paths["chart"])
    report.copy_assets(out / "assets", ("report.css",))
    report.render_template("study_results.html", {"s": summary, "assets": "assets", "chart": "preference.png"},
                           paths["page"])
    return paths
