"""Do turn prompts turn at any text-guidance weight or phrasing? (issue 12, "find out why turns are lost")

    python scripts/turn_probe.py [--heading gen|ret]   # ~2 min on 2 cores

First the drift of a straight walk at w_text 0 / 1 / 2 (6 seeds). Then, for w_text 2 / 4 / 6, it generates the two Bandai turn labels in all 7 styles (the label's canonical
phrasing, seed = style index, `flowreel generate` defaults otherwise) and three free phrasings
(5 seeds each), and prints the facing change over the clip in degrees (flowcore.evaluation.judge.turn_degrees:
left = counter-clockwise seen from above, > 0) and the share that turns the asked way by >= 45.
With --crops DATA it first checks the training data: do the 4-s windows the model trains on
(121 frames at a uniform random start) of the turn takes contain the turn?
"""

from __future__ import annotations

import numpy as np
import torch
import yaml

from flowcore.model import api
from flowcore.training.data import PROMPT_DIR, bandai_prompts
from flowcore.evaluation.judge import turn_degrees


def degrees(e: api.Engine, prompt: str, seed: int, w_text: float, heading: str = "gen") -> float:
    m = api.generate(e, prompt, seconds=4.0, seed=seed, w_text=w_text, heading=heading)[0]
    return turn_degrees(m.positions(), m.skeleton, m.fps)


def crops(data: str, n_clips: int = 40, per_clip: int = 5) -> None:
    from flowcore.evaluation.common import clip_motion
    from flowcore.evaluation.evaluator import CacheView

    v = CacheView(data)
    rng = np.random.default_rng(0)
    for content, sign in (("walk-turn-left", 1), ("walk-turn-right", -1)):
        clips = [int(c) for c in v.clips("train", None) if content in v.label_key(c)]
        lens, whole, win = [], [], []
        for c in clips[:n_clips]:
            m = clip_motion(v, c)
            lens.append(m.n_frames)
            whole.append(sign * turn_degrees(m.positions(), m.skeleton, m.fps) >= 45)
            for _ in range(per_clip):
                s = 0 if m.n_frames <= 121 else int(rng.integers(0, m.n_frames - 121))
                w = m.take(slice(s, s + 121))
                win.append(sign * turn_degrees(w.positions(), w.skeleton, w.fps) >= 45)
        print(f"train {content}: {len(clips)} clips, median {int(np.median(lens))} frames; turn the labelled way "
              f">= 45 deg: whole clips {np.mean(whole):.2f}, random 4-s windows {np.mean(win):.2f}", flush=True)


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--crops", metavar="DATA", default=None, help="data cache to check the training windows of")
    ap.add_argument("--heading", choices=("ret", "gen"), default="gen",
                    help="decode the facing from x_ret's root row or x_gen's yaw velocity (default gen)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.crops:
        crops(args.crops)
    e = api.Engine.load()
    styles = list(yaml.safe_load((PROMPT_DIR / "bandai.yaml").read_text())["styles"])
    for w in (0.0, 1.0, 2.0):  # straight walks: does the facing drift, and with which guidance?
        d = [degrees(e, "a person walks forward", k, w, args.heading) for k in range(6)]
        print(f"w_text {w:g}  'a person walks forward' (6 seeds): median {np.median(d):+.0f}  "
              f"{np.round(d).astype(int).tolist()}", flush=True)
    for w in (2.0, 4.0, 6.0):
        for content, sign in (("walk-turn-left", 1), ("walk-turn-right", -1)):
            d = np.array([degrees(e, bandai_prompts(content, st)[0], k, w, args.heading) for k, st in enumerate(styles)])
            print(f"w_text {w:g}  {content:16s} median {np.median(d):+5.0f}  right way >= 45: {np.mean(sign * d >= 45):.2f}"
                  f"  {np.round(d).astype(int).tolist()}", flush=True)
    for p in ("a person turns left", "a person walks and turns around to the left",
              "a person walks in a circle to the left"):
        d = [degrees(e, p, k, 2.0, args.heading) for k in range(5)]
        print(f"w_text 2  {p!r}: {np.round(d).astype(int).tolist()}", flush=True)


if __name__ == "__main__":
    main()
