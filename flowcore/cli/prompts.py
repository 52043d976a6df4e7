"""`flowreel prompts`: what the model was trained on, and whether a prompt is near it (issue 25)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "prompts", help="list the actions and styles the model knows; check prompts against them",
        description="List the actions, styles and other motions the model was trained on, with example "
                    "phrasings. With PROMPT arguments, say for each whether it is near a training caption "
                    "(text-encoder similarity at least the model's threshold, chosen on phrasings held out "
                    "of training) and name the closest known prompts. Exit code 0 either way.")
    p.add_argument("check", nargs="*", metavar="PROMPT", help="prompts to check")
    p.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped default model)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--build", type=Path, default=None, metavar="CACHE",
                   help="(re)build the checkpoint's vocabulary from the training cache it was trained on "
                        "(`flowreel data build` output) and choose the threshold; writes vocabulary.json and "
                        "vocabulary.safetensors into the checkpoint directory")
    p.add_argument("--corpora", default=None, metavar="LIST",
                   help="with --build: only the cache's clips of these corpora (comma list of bandai1, bandai2, "
                        "mixamo; default all), for a model trained on part of the cache")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from flowcore.base.errors import InputError
    from flowcore.model import api
    from flowcore.model.vocabulary import load_vocabulary, save_vocabulary

    engine = api.Engine.load(args.checkpoint)
    if args.build is not None:
        from flowcore.evaluation.vocabulary import build_vocabulary

        corpora = [c.strip() for c in args.corpora.split(",") if c.strip()] if args.corpora else None
        vocab, vectors = build_vocabulary(args.build, engine.text, corpora)
        save_vocabulary(vocab, vectors, engine.checkpoint)
        print(f"flowreel prompts: wrote the vocabulary of {engine.checkpoint} ({len(vocab.captions)} captions, "
              f"threshold {vocab.threshold}): {json.dumps(vocab.selection['check'])}", file=sys.stderr)
    loaded = load_vocabulary(engine.checkpoint)
    if loaded is None:
        raise InputError("this checkpoint has no vocabulary; build it with `flowreel prompts --build CACHE "
                         "--checkpoint DIR`", engine.checkpoint)
    vocab = loaded[0]
    checks = engine.check_prompts(args.check) if args.check else []
    if args.json:
        out = {"checkpoint": str(engine.checkpoint), "actions": vocab.actions, "styles": vocab.styles,
               "motions": vocab.motions, "captions": len(vocab.captions), "threshold": vocab.threshold,
               "selection": {k: v for k, v in vocab.selection.items() if k in ("choose", "check", "threshold")},
               "checks": [{"prompt": c.prompt, **c.to_json()} for c in checks]}
        print(json.dumps(out, indent=1))
        return 0
    if checks:
        for c in checks:
            if c.known:
                print(f"known    {c.similarity:.2f}  {c.prompt}   (closest: \"{c.closest[0][0]}\")" if c.closest
                      else f"known    {c.prompt}")
            else:
                print(f"UNKNOWN  {c.similarity:.2f}  {c.prompt}")
                for cap, sim in c.closest:
                    print(f"           {sim:.2f}  {cap}")
        print(f"(threshold {vocab.threshold:.2f}; `flowreel prompts` without arguments lists what the model knows)")
        return 0
    print(_listing(vocab))
    return 0


def _listing(vocab) -> str:
    lines = [f"Actions ({len(vocab.actions)}), with phrasings it was trained on:"]
    for label, phr in vocab.actions.items():
        lines.append(f"  {label:<22} " + " | ".join(phr[:3]))
    lines.append(f"Styles ({len(vocab.styles)}), said after the action (\"a person walks forward happily\"):")
    for label, phr in vocab.styles.items():
        lines.append(f"  {label:<22} " + (" | ".join(phr[:3]) or "(no style words)"))
    if vocab.motions:
        names = list(vocab.motions)
        lines.append(f"Other motions ({len(names)}, Mixamo; captions are the motion names and descriptions), e.g.:")
        for n in names[:: max(1, len(names) // 8)][:8]:
            lines.append(f"  \"{vocab.motions[n][0]}\"")
    sel = vocab.selection.get("check", {})
    lines.append(f"A prompt warns when its similarity to every training caption is below {vocab.threshold:.2f} "
                 f"(on held-out checks: {_pct(sel.get('known_warned'))} of {sel.get('known', '?')} known phrasings "
                 f"warned, {_pct(sel.get('unknown_warned'))} of {sel.get('unknown', '?')} unknown prompts).")
    lines.append("Check prompts: flowreel prompts \"a person ...\" \"...\"")
    return "\n".join(lines)


def _pct(x) -> str:
    return "?" if x is None else f"{100 * x:.0f}%"
