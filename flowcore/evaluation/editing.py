"""Editing (paper Sec. Motion Editing; issue 6): `evaluate_edit`, automatic proxies for the paper's
user study (edit accuracy by evaluator retrieval, source preservation by DTW), FlowEdit against
regeneration and MDM-style inpainting, its Markdown table and trade-off plot. Settings:
flowcore.evaluation.settings. Protocol: docs/RESULTS.md, "Editing".
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flowcore.base.errors import InputError
from flowcore.evaluation.common import (
    aggregate,
    check_compatible,
    clip_motion,
    eval_hash,
    grid_steps,
    load_engine,
    mean_cell,
    mm_cell,
    model_frames,
    motion_x_gen,
    pad_batch,
    progress_bar,
    share_text_encoder,
    transport_batch,
)
from flowcore.evaluation.evaluator import CacheView, Evaluator
from flowcore.evaluation.settings import EditSettings

LOWER_BODY_ROLES = ("left_hip", "left_knee", "left_ankle", "left_toe", "right_hip", "right_knee", "right_ankle",
                    "right_toe")
HAND_FAMILIES = {
    "wave": ("wave-left-hand", "wave-right-hand", "wave-both-hands"),
    "raise": ("raise-up-left-hand", "raise-up-right-hand", "raise-up-both-hands"),
}


@dataclasses.dataclass
class EditSpec:
    clip: int
    family: str  # style | hand
    source_prompt: str
    target_prompt: str
    candidates: list[str]
    target_index: int
    source_index: int


def _bandai_styles() -> list[str]:
    from flowcore.training.data import _prompt_file

    return list(_prompt_file("bandai")["styles"].keys())


def label_prompt(content: str, style: str) -> str:
    """The canonical phrasing of a Bandai label (first template, first action, first manner)."""
    from flowcore.training.data import bandai_prompts

    return bandai_prompts(content, style)[0]


def edit_specs(view: CacheView, split: str, limit: int | None, families: Sequence[str] = ("style", "hand")
               ) -> list[EditSpec]:
    """One edit per (clip, family) for non-mirrored Bandai clips of the split; hash order, families
    interleaved; `limit` first."""
    from flowcore.training.data import BANDAI_STYLES, clip_corpus

    order = _bandai_styles()
    per: dict[str, list[EditSpec]] = {f: [] for f in families}
    for c in view.clips(split, ["bandai"]):
        lab = view.bandai_label(int(c))
        if lab is None or view.mirrored[c] or view.clip_len[c] < 3:
            continue
        content, style = lab
        # the candidates: the styles of the clip's own dataset (Bandai 2 and 1 have their own sets;
        # mixing them would add near-synonyms such as elderly / old as wrong answers)
        own = BANDAI_STYLES.get(clip_corpus(str(view.source[c]), str(view.name[c])), ())
        styles = [s for s in order if s in own]
        h = eval_hash(f"edit/{view.name[c]}")
        if "style" in per and style in styles:
            cands = [label_prompt(content, st) for st in styles]
            si = styles.index(style)
            ti = (si + 1 + int(h * 1e6) % (len(styles) - 1)) % len(styles)
            per["style"].append(EditSpec(int(c), "style", cands[si], cands[ti], cands, ti, si))
        fam = next((v for v in HAND_FAMILIES.values() if content in v), None)
        if "hand" in per and fam is not None:
            cands = [label_prompt(ct, style) for ct in fam]
            si = fam.index(content)
            ti = (si + 1 + int(h * 1e6) % (len(fam) - 1)) % len(fam)
            per["hand"].append(EditSpec(int(c), "hand", cands[si], cands[ti], cands, ti, si))
    for f in per:
        per[f].sort(key=lambda e: eval_hash(f"edit/{e.family}/{view.name[e.clip]}"))
    out: list[EditSpec] = []
    i = 0
    while any(i < len(v) for v in per.values()):
        for f in families:
            if i < len(per[f]):
                out.append(per[f][i])
        i += 1
    return out if limit is None else out[:limit]


def known_channels(layout: Any, skeleton: Any, family: str) -> np.ndarray:
    """[D] bool: the channels MDM-style inpainting keeps from the source. style: the root trajectory
    (x_gen root velocities/height, the root's ric/velocity rows, x_ret's root row); hand: that plus
    the pelvis rotation (x_gen's root rotation and every copy of it in x_ret, which the root's children
    hold), every lower-body joint's x_gen rows and x_ret row, and the foot contacts."""
    J = layout.J
    k = np.zeros(layout.D, bool)
    k[0:4] = True
    ric0, vel0 = layout.gen_ric.start, layout.gen_vel.start
    joints = [0]
    if family == "hand":
        joints += [skeleton.index(r) for r in LOWER_BODY_ROLES]
        k[layout.gen_contacts] = True
    if family == "hand":  # the pelvis rotation is also held by the root's upper-body children (Spine)
        for c in skeleton.children(0):
            k[layout.D_gen + 12 * c + 3: layout.D_gen + 12 * c + 9] = True
    for j in joints:
        k[ric0 + 3 * j: ric0 + 3 * j + 3] = True
        k[vel0 + 3 * j: vel0 + 3 * j + 3] = True
        k[layout.D_gen + 12 * j: layout.D_gen + 12 * j + 12] = True
        if family == "hand":
            r0 = layout.gen_rot6d.start + 6 * j
            k[r0: r0 + 6] = True
    assert J == skeleton.num_joints
    return k


def inpaint_sample(model: torch.nn.Module, cond: Any, x_src: torch.Tensor, known: torch.Tensor,
                   frame_mask: torch.Tensor | None, steps: int, w_text: float, w_skel: float, seed: int) -> torch.Tensor:
    """MDM-style inpainting with the flow (Euler): before each step the known channels of x_tau are
    replaced by (1 - tau) eps + tau x_src (fresh eps), and at the end by x_src. x_src [B, T, D]
    normalised; known [D] or [B, T, D] bool."""
    from flowcore.model.flow import cfg_velocity, cfg_x1, check_finite, eval_mode, noise

    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    B, T, D = x_src.shape
    known = known.to(torch.bool).expand(B, T, D)
    x = noise((B, T, D), 0, gen)
    h = 1.0 / steps
    with eval_mode(model):
        for i in range(steps):
            t = i * h
            x = torch.where(known, (1 - t) * noise((B, T, D), 0, gen) + t * x_src, x)
            tau = torch.full((B,), t)
            if i == steps - 1:
                x = cfg_x1(model, x, tau, cond, w_text, w_skel, frame_mask)
            else:
                x = x + h * cfg_velocity(model, x, tau, cond, w_text, w_skel, frame_mask)
            check_finite(x, i + 1, steps, t + h, what="inpainting")
    x = torch.where(known, x_src, x)
    if frame_mask is not None:
        x = x * frame_mask[..., None]
    return x


def dtw(a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray]:
    """Dynamic time warping of sequences a [T, d], b [U, d] (Euclidean frame cost). Returns (mean
    cost per step of the optimal path, path [K, 2] of (i, j))."""
    from scipy.spatial.distance import cdist

    a = np.asarray(a, np.float64).reshape(len(a), -1)
    b = np.asarray(b, np.float64).reshape(len(b), -1)
    C = cdist(a, b)
    T, U = C.shape
    D = np.full((T + 1, U + 1), np.inf)
    D[0, 0] = 0.0
    for i in range(1, T + 1):
        prev, cur, ci = D[i - 1], D[i], C[i - 1]
        diag_up = np.minimum(prev[:-1], prev[1:]) + ci  # from (i-1, j-1) or (i-1, j)
        run = np.inf
        for j in range(1, U + 1):  # the (i, j-1) dependency is sequential
            run = min(diag_up[j - 1], run + ci[j - 1])
            cur[j] = run
    i, j = T, U
    path = [(i - 1, j - 1)]
    while i > 1 or j > 1:
        cands = [(D[i - 1, j - 1], i - 1, j - 1), (D[i - 1, j], i - 1, j), (D[i, j - 1], i, j - 1)]
        _, i, j = min(cands, key=lambda x: x[0])
        path.append((i - 1, j - 1))
    p = np.array(path[::-1])
    return float(C[p[:, 0], p[:, 1]].mean()), p


def preservation(src_pos: np.ndarray, out_pos: np.ndarray, skeleton: Any, fps: float, family: str) -> dict[str, float]:
    """Source-preservation proxies (cm, s): root-path DTW, DTW timing offset, lower-body distance."""
    T = min(len(src_pos), len(out_pos))
    a, b = np.asarray(src_pos)[:T], np.asarray(out_pos)[:T]
    root_cost, _ = dtw(a[:, 0, [0, 2]], b[:, 0, [0, 2]])
    lb = [skeleton.index(r) for r in LOWER_BODY_ROLES]
    ra = a[:, lb] - a[:, :1]
    rb = b[:, lb] - b[:, :1]
    _, path = dtw(np.concatenate([a[:, 0], ra.reshape(T, -1)], 1), np.concatenate([b[:, 0], rb.reshape(T, -1)], 1))
    out = {"root_dtw_cm": root_cost, "timing_s": float(np.abs(path[:, 0] - path[:, 1]).mean() / fps)}
    out["lower_body_cm"] = float(np.linalg.norm(ra - rb, axis=-1).mean()) if family == "hand" else float("nan")
    return out


def evaluate_edit(evaluator: Evaluator | str | Path, data: str | Path, checkpoint: str | Path | None = None,
                  settings: EditSettings | None = None, split: str = "test", progress: bool = True,
                  view: CacheView | None = None) -> dict[str, Any]:
    """Automatic editing proxies (protocol: docs/RESULTS.md, "Editing")."""
    s = settings or EditSettings()
    t_start = time.time()
    ev = evaluator if isinstance(evaluator, Evaluator) else Evaluator.load(evaluator)
    view = view or CacheView(data)
    engine = load_engine(checkpoint)
    share_text_encoder(ev, engine)
    check_compatible(engine, view, ev)
    frames = model_frames(engine, s.frames)
    specs = edit_specs(view, split, s.limit, s.families)
    if not specs:
        raise InputError(f"no Bandai clips of the {split!r} split to edit (style/hand families)", view.root)
    lay = view.layout
    L = [min(int(view.clip_len[e.clip]), frames) for e in specs]
    src_feats = [view.clip_features(e.clip, n) for e, n in zip(specs, L)]
    skels = [view.skeleton(e.clip) for e in specs]
    src_pos = [clip_motion(view, e.clip, f).positions() for e, f in zip(specs, src_feats)]
    cand_emb = {p: e for p, e in zip(sorted({c for e in specs for c in e.candidates}),
                                     ev.embed_text(sorted({c for e in specs for c in e.candidates})))}

    def score(feats: Sequence[np.ndarray], positions: Sequence[np.ndarray]) -> list[dict[str, float]]:
        emb = ev.embed_motion([motion_x_gen(f, sk, view.fps, s.embed_from) for f, sk in zip(feats, skels)])
        rows = []
        for e, m, sp, op, sk in zip(specs, emb, src_pos, positions, skels):
            sims = np.array([cand_emb[c] @ m for c in e.candidates])
            best = int(np.argmax(sims))
            r = {"edit_acc": float(best == e.target_index), "kept_source_label": float(best == e.source_index)}
            r.update(preservation(sp, op, sk, view.fps, e.family))
            rows.append(r)
        return rows

    def decode_all(ys: Sequence[torch.Tensor]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        feats = [engine.denormalise(y) for y in ys]
        pos = [engine.decode(y, sk, {}).positions() for y, sk in zip(ys, skels)]
        return feats, pos

    methods: dict[str, list[dict[str, float]]] = {}
    methods["source (unedited)"] = score(src_feats, src_pos)
    n_jobs = len(specs) * (len(s.taus) + 2)
    bar = progress_bar(n_jobs, "edit", progress)
    for tau in s.taus:
        ys: list[torch.Tensor] = []
        for b in range(0, len(specs), s.batch):
            ch = slice(b, b + s.batch)
            ys += transport_batch(engine, src_feats[ch], skels[ch], skels[ch], [e.source_prompt for e in specs[ch]],
                                  [e.target_prompt for e in specs[ch]], tau, grid_steps(tau, s.steps), s.w_src, s.w_tgt,
                                  s.seed + b)
            bar.update(len(specs[ch]))
        methods[f"FlowEdit tau_min={tau:g}"] = score(*decode_all(ys))
    # regeneration and inpainting baselines
    from flowcore.model.flow import sample

    regen: list[torch.Tensor] = []
    inpaint: list[torch.Tensor] = []
    for b in range(0, len(specs), s.batch):
        ch = slice(b, b + s.batch)
        x, fm = pad_batch(engine, src_feats[ch])
        cond = engine.condition([e.target_prompt for e in specs[ch]], skels[ch])
        xr = sample(engine.model, cond, x.shape[1], frame_mask=fm, solver=s.gen_solver, steps=s.gen_steps,
                    w_text=s.w_text, w_skel=s.w_skel, seed=s.seed + 1 + b)
        regen += [xr[i, : len(f)] for i, f in enumerate(src_feats[ch])]
        bar.update(len(specs[ch]))
        known = torch.stack([torch.from_numpy(known_channels(lay, sk, e.family)) for e, sk in zip(specs[ch], skels[ch])])
        xi = inpaint_sample(engine.model, cond, x, known[:, None, :], fm, s.gen_steps, s.w_text, s.w_skel,
                            seed=s.seed + 2 + b)
        inpaint += [xi[i, : len(f)] for i, f in enumerate(src_feats[ch])]
        bar.update(len(specs[ch]))
    bar.close()
    methods["regenerate (target prompt)"] = score(*decode_all(regen))
    methods["MDM-style inpainting"] = score(*decode_all(inpaint))

    families: dict[str, Any] = {}
    for fam in s.families:
        idx = [i for i, e in enumerate(specs) if e.family == fam]
        if not idx:
            continue
        n_cand = len(specs[idx[0]].candidates)
        families[fam] = {"n": len(idx), "chance": 1.0 / n_cand,
                         "methods": {m: aggregate([rows[i] for i in idx]) for m, rows in methods.items()}}
    return {"evaluation": "edit", "data": str(view.root), "split": split, "checkpoint": str(engine.checkpoint),
            "checkpoint_hash": engine.checkpoint_hash, "model_step": int(engine.sidecar.step),
            "evaluator": str(ev.path) if ev.path else None, "frames": frames, "fps": view.fps,
            "settings": dataclasses.asdict(s), "edits": len(specs), "families": families,
            "edit_list": [{"clip": str(view.name[e.clip]), "family": e.family, "source": e.source_prompt,
                           "target": e.target_prompt} for e in specs],
            "wall_s": round(time.time() - t_start, 1), "threads": torch.get_num_threads()}


def edit_markdown(res: dict[str, Any], plot: str | None = None) -> str:
    s = res["settings"]
    lines = [f"{res['edits']} edits of `{res['split']}` Bandai clips (first {res['frames']} frames). FlowEdit: Euler, "
             f"grid of {s['steps']} steps over [0, 1], w_text {s['w_src'][1]} -> {s['w_tgt'][1]}, w_skel "
             f"{s['w_src'][0]}; baselines: {s['gen_solver']} x {s['gen_steps']}, w_text {s['w_text']}. Edit accuracy = "
             "the evaluator retrieves the target prompt among the family's candidates; preservation against the "
             "source: root-path DTW (cm), timing offset along the DTW path (s), lower-body distance (cm, hand edits: "
             "the unedited part). Cells: mean (median for distances).", ""]
    for fam, d in res["families"].items():
        lines += [f"**{fam} edits** ({d['n']}, chance {d['chance']:.3f})", "",
                  "| Method | Edit acc ↑ | Kept source label | Root DTW cm ↓ | Timing s ↓ | Lower body cm ↓ |",
                  "|---|---|---|---|---|---|"]
        for m, a in d["methods"].items():
            lines.append(f"| {m} | {mean_cell(a, 'edit_acc')} | {mean_cell(a, 'kept_source_label')} | "
                         f"{mm_cell(a, 'root_dtw_cm', 2)} | {mm_cell(a, 'timing_s', 3)} | {mm_cell(a, 'lower_body_cm', 2)} |")
        lines.append("")
    if plot:
        lines.append(f"![edit trade-off]({plot})")
    lines.append(f"{res['checkpoint']} (step {res['model_step']}); {res['wall_s']} s on {res['threads']} thread(s).")
    return "\n".join(lines) + "\n"


def plot_edit_tradeoff(res: dict[str, Any], path: str | Path) -> Path:
    """Edit accuracy vs source preservation: FlowEdit over tau_min (line), the baselines (points).
    x = root-path DTW (style) / lower-body distance (hand), cm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fams = list(res["families"].items())
    fig, axes = plt.subplots(1, max(1, len(fams)), figsize=(5.2 * max(1, len(fams)), 4.2), squeeze=False)
    for ax, (fam, d) in zip(axes[0], fams):
        xkey = "lower_body_cm" if fam == "hand" else "root_dtw_cm"
        meth = d["methods"]
        fe = [(float(m.split("=")[1]), a) for m, a in meth.items() if m.startswith("FlowEdit")]
        xs = [a[xkey]["mean"] for _, a in fe]
        ys = [a["edit_acc"]["mean"] for _, a in fe]
        ax.plot(xs, ys, "o-", color="C0", label="FlowEdit (ours)")
        for i, ((tau, _), x, y) in enumerate(zip(fe, xs, ys)):
            ax.annotate(f"τ={tau:g}", (x, y), textcoords="offset points", xytext=(4, 4 if i % 2 else -11), fontsize=8)
        for name, mk, col in (("regenerate (target prompt)", "s", "C3"), ("MDM-style inpainting", "^", "C2"),
                              ("source (unedited)", "x", "k")):
            if name in meth:
                ax.plot([meth[name][xkey]["mean"]], [meth[name]["edit_acc"]["mean"]], mk, color=col, label=name,
                        markersize=8)
        ax.axhline(d["chance"], color="grey", ls=":", lw=1, label="chance")
        ax.set_xlabel(("lower-body distance" if fam == "hand" else "root-path DTW") + " to source (cm) ← more preserved")
        ax.set_ylabel("edit accuracy (evaluator retrieval) ↑")
        ax.set_title(f"{fam} edits (n={d['n']})")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    from flowcore.base.atomic import atomic_write

    path = Path(path)
    try:
        atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=120))
    finally:
        plt.close(fig)
    return path
