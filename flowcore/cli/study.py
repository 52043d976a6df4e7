"""`flowreel study`: user-study packages and their analysis.

  flowreel study analyze RESPONSES... --key private/key.json --out results/
  flowreel study analyze --db STUDY/private/answers.sqlite --key STUDY/private/key.json --out results/
  flowreel study build JOB [--out-root out] [--new-secret]   (re-package from an existing run's motions)
  flowreel study serve STUDY_DIR [--host 127.0.0.1] [--port 8000] [--db FILE]
  flowreel study export STUDY_DIR --format csv --out DIR
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from flowcore.cli.common import add_root_options


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "study", help="build A/B user-study packages and analyse the responses",
        description="A/B user studies (paper Sec. Perceptual Evaluation). `analyze` reads the JSON/CSV files "
                    "participants downloaded, drops those failing attention checks, and writes a results page, "
                    "a bar chart and a JSON summary. `build` re-packages the studies of a job from the motions "
                    "of an existing run.")
    sub = p.add_subparsers(dest="study_command", metavar="SUBCOMMAND")
    a = sub.add_parser("analyze", help="analyse downloaded responses against the private key",
                       description="Per criterion and item: share preferring each method, 95%% Wilson "
                                   "interval, two-sided exact binomial test; excludes participants failing "
                                   "the attention checks.")
    a.add_argument("responses", nargs="*", type=Path, help="response files (.json or .csv) as downloaded")
    a.add_argument("--db", type=Path, default=None,
                   help="the answers database of `flowreel study serve` (private/answers.sqlite)")
    a.add_argument("--key", required=True, type=Path, help="the study's private/key.json")
    a.add_argument("--out", required=True, type=Path, help="folder for results.html, preference.png, summary.json")
    a.add_argument("--json", action="store_true", help="print the summary as JSON instead of text")
    a.set_defaults(func=run_analyze)
    b = sub.add_parser("build", help="(re)build the study packages of a job from an existing run",
                       description="Builds participant/ and private/ for each study of JOB from the motions a "
                                   "previous `flowreel run` wrote under the output folder; the clips are "
                                   "rendered with the study's own render spec (no labels). The secret that "
                                   "decides order and sides is reused from private/key.json unless "
                                   "--new-secret is given.")
    b.add_argument("job", type=Path, help="job file (YAML)")
    add_root_options(b, "output root of the run")
    b.add_argument("--study", action="append", default=None, help="only this study id (repeatable)")
    b.add_argument("--new-secret", action="store_true",
                   help="draw a new secret (new order and sides; earlier responses no longer match the key)")
    b.set_defaults(func=run_build)
    v = sub.add_parser("serve", help="host the study: serve the participant folder, store every answer",
                       description="Serves STUDY_DIR/participant/ over HTTP (Starlette + uvicorn) and stores each "
                                   "answer in SQLite as it is given (STUDY_DIR/private/answers.sqlite unless --db). "
                                   "The recruitment platform comes from the study's `platform:` entry in the job "
                                   "(recorded in private/key.json). Listens on 127.0.0.1: put your HTTPS reverse "
                                   "proxy in front (docs/STUDY.md).")
    v.add_argument("study_dir", type=Path, help="the study folder (holds participant/ and private/)")
    v.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1)")
    v.add_argument("--port", type=int, default=8000, help="port (default: 8000)")
    v.add_argument("--db", type=Path, default=None, help="answers database (default: STUDY_DIR/private/answers.sqlite)")
    v.add_argument("--key", type=Path, default=None, help="study key (default: STUDY_DIR/private/key.json)")
    v.add_argument("--trusted-proxy", default="127.0.0.1",
                   help="addresses whose X-Forwarded-For is believed (rate limits per client; default 127.0.0.1)")
    v.add_argument("--rate", type=float, default=10.0, help="API requests per second per client address (default 10)")
    v.set_defaults(func=run_serve)
    e = sub.add_parser("export", help="export clips and a trial list for Qualtrics / Gorilla / jsPsych / PsychoPy",
                       description="Copies the participant clips and writes trials.csv (one row per trial: set, "
                                   "position, trial id, clip, sides) and criteria.csv. Reads only the participant "
                                   "folder, so the export is as blind as the study.")
    e.add_argument("study_dir", type=Path, help="the study folder (holds participant/)")
    e.add_argument("--format", choices=("csv",), default="csv", help="trial list format (csv)")
    e.add_argument("--out", required=True, type=Path, help="export folder")
    e.set_defaults(func=run_export)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def run_analyze(args: argparse.Namespace) -> int:
    from flowcore.batch import study as S

    from flowcore.base.errors import InputError

    key = S.load_key(args.key)
    if not args.responses and args.db is None:
        raise InputError("give response files and/or --db (the database of `flowreel study serve`)", args.key)
    responses = S.load_responses(args.responses)
    if args.db is not None:
        from flowcore.batch import study_server_analyze as A

        summary = A.analyze_db(args.db, key, responses)
        paths = A.write_db_results(summary, key, args.db, args.out)
    else:
        summary = S.analyze(responses, key)
        paths = S.write_results(summary, args.out)
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    parts = summary["participants"]
    print(f"study {summary['study']}: {parts['included']} of {parts['total']} participants included "
          f"({parts['excluded']} failed attention checks)")
    for cmp in summary["comparisons"]:
        m1, m2 = cmp["methods"]
        for c in summary["criteria"]:
            d = cmp["criteria"][c["id"]]
            if not d["n"]:
                continue
            lo, hi = d["ci95"][m1]
            print(f"  {c['label']:<20} {m1} {d['share'][m1] * 100:5.1f}% [{lo * 100:.1f}, {hi * 100:.1f}] vs "
                  f"{m2}  n={d['n']}  p={d['p_value']:.3g}")
    h = summary.get("hosted")
    if h:
        c = h["completion_s"]
        print(f"  database: {', '.join(f'{v} {k}' for k, v in sorted(h['status'].items()))}; {h['answers']} answers"
              + (f"; median completion {c['median'] / 60:.1f} min" if c["n"] else ""))
    for name, path in paths.items():
        print(f"  {name}: {path}")
    return 0


def run_serve(args: argparse.Namespace) -> int:
    from flowcore.batch import study as S
    from flowcore.batch.study_server import ServerConfig, serve
    from flowcore.batch.study_server_platforms import StudyPlatform

    key_path = args.key or args.study_dir / "private" / "key.json"
    db_path = args.db or args.study_dir / "private" / "answers.sqlite"
    key = S.load_key(key_path)
    platform = StudyPlatform.model_validate(key.get("platform") or {"name": "link"})
    cfg = ServerConfig(study_dir=args.study_dir, db_path=db_path, key_path=key_path, platform=platform,
                       api_rate=args.rate, api_burst=max(10, int(6 * args.rate)))
    serve(cfg, host=args.host, port=args.port, trusted_proxies=args.trusted_proxy)
    return 0


def run_export(args: argparse.Namespace) -> int:
    from flowcore.batch.study_server_export import export_csv

    res = export_csv(args.study_dir, args.out)
    print(f"exported {res['trials']} trials of {res['sets']} set(s) and {res['clips']} clips: "
          f"{res['trials_csv']}, {res['criteria_csv']}, {res['clips_dir']}/")
    return 0


def run_build(args: argparse.Namespace) -> int:
    from flowcore.batch import study as S
    from flowcore.base.errors import InputError
    from flowcore.batch.jobs import load_job
    from flowcore.batch.layout import Layout

    job = load_job(args.job, data_root=args.data_root)
    layout = Layout(job.output_dir(args.out_root))
    chosen = [s for s in job.studies if not args.study or s.id in args.study]
    if not chosen:
        raise InputError("the job has no study" + (f" named {', '.join(args.study)}" if args.study else ""), args.job)
    for st in chosen:
        import secrets

        motions = {t: layout.motion_npz(t) for it in st.items for t in (it.a, it.b, it.source) if t}
        spec = S.study_render_spec(job.defaults.render.model_dump(), st.render)
        pkg = S.build_study(st, motions, layout.study_dir(st.id), render=spec, progress=sys.stderr.isatty(),
                            secret=secrets.token_bytes(32) if args.new_secret else None,
                            platform=S.study_platform(job, st))
        print(f"study {st.id}: participant folder {pkg.participant_dir} ({', '.join(map(str, pkg.trials_per_set))} "
              f"trials per set); key {pkg.key_path} (keep private)")
    return 0
