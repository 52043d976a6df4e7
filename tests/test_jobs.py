"""Job files: schema errors with file:line:column, safe YAML, sweeps/samples/references, path
resolution, output-folder safety, the example jobs, and `flowreel validate`."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest

from flowcore.cli.main import main
from flowcore.base.errors import InputError, JobError
from flowcore.batch.jobs import load_job, parse_job, safe_output_path
from flowcore.batch.layout import Layout

REPO = Path(__file__).resolve().parents[1]


def err(text: str, tmp: Path, name: str = "job.yaml") -> JobError:
    with pytest.raises(JobError) as info:
        parse_job(text, tmp / name)
    return info.value


def where(e: JobError) -> tuple[int, int]:
    return e.line, e.column


# ------------------------------------------------------------------------------------------------
# errors point at the right place
# ------------------------------------------------------------------------------------------------

CASES = [
    # (name, yaml, (line, col), message pattern)
    ("unknown key", "tasks:\n  - id: a\n    kind: generate\n    prompt: x\n    tau_mn: 3\n", (5, 5),
     r"unknown key 'tau_mn'.*expected one of: .*prompt"),
    ("unknown top-level key", "taks: []\ntasks:\n  - {id: a, kind: generate, prompt: x}\n", (1, 1),
     r"unknown key 'taks' \(did you mean 'tasks'\?\)"),
    ("wrong type", "tasks:\n  - id: a\n    kind: generate\n    prompt: x\n    steps: many\n", (5, 12),
     r"steps: Input should be a valid integer \(got 'many'\)"),
    ("bool for a number", "tasks:\n  - {id: a, kind: generate, prompt: x, seconds: yes}\n", (2, 49),
     r"seconds: Input should be a valid number"),
    ("missing key", "tasks:\n  - id: a\n    kind: edit\n    source: b\n", (2, 5), r"missing required key 'prompt'"),
    ("unknown kind", "tasks:\n  - id: a\n    kind: generat\n", (3, 11), r"'kind' must be one of generate, edit"),
    ("unknown reference", "tasks:\n  - {id: walk, kind: generate, prompt: x}\n"
     "  - {id: b, kind: edit, source: wlak, prompt: y}\n", (3, 33), r"unknown task id 'wlak' \(did you mean 'walk'"),
    ("cycle", "tasks:\n  - {id: a, kind: edit, source: b, prompt: x, source_prompt: s}\n"
     "  - {id: b, kind: edit, source: a, prompt: y, source_prompt: s}\n", (2, 33), r"cycle.*a -> b -> a"),
    ("self cycle", "tasks:\n  - {id: a, kind: retarget, source: a, target_skeleton: tall}\n", (2, 37), r"cycle"),
    ("duplicate id", "tasks:\n  - {id: a, kind: generate, prompt: x}\n  - {id: a, kind: generate, prompt: y}\n",
     (3, 10), r"duplicate task id 'a' \(first used by tasks\[0\] at line 2\)"),
    ("duplicate key", "tasks:\n  - id: a\n    id: b\n", (3, 5), r"duplicate key 'id' \(first given at line 2"),
    ("missing file", "tasks:\n  - {id: a, kind: import, source: nothere.bvh}\n", (2, 35), r"file not found: .*nothere.bvh"),
    ("wrong file type", "tasks:\n  - {id: a, kind: import, source: clip.txt}\n", (2, 35), r"expected a .bvh / .bvh.gz / .npz"),
    ("python object tag", "tasks:\n  - !!python/object:os.system {id: a}\n", (2, 5), r"tag .*python/object.* not allowed"),
    ("python apply tag", "x: !!python/object/apply:os.system ['touch zz']\ntasks: []\n", (1, 4), r"not allowed"),
    ("slug", "tasks:\n  - {id: ../evil, kind: generate, prompt: x}\n", (2, 10), r"expected a slug"),
    ("uppercase id", "tasks:\n  - {id: Walk, kind: generate, prompt: x}\n", (2, 10), r"expected a slug"),
    ("bad sweep value", "tasks:\n  - id: a\n    kind: edit\n    source: x.bvh\n    prompt: p\n    source_prompt: q\n"
     "    sweep:\n      tau_min: [0.1, abc]\n", (8, 22), r"sweep.tau_min\[1\]: Input should be a valid number"),
    ("sweep out of range", "tasks:\n  - id: a\n    kind: generate\n    prompt: p\n    sweep:\n      steps: [10, 0]\n",
     (6, 19), r"sweep.steps\[1\]: Input should be greater than or equal to 1"),
    ("unsweepable", "tasks:\n  - id: a\n    kind: generate\n    prompt: p\n    sweep:\n      source: [1]\n", (6, 7),
     r"'source' cannot be swept"),
    ("swept and given", "tasks:\n  - id: a\n    kind: generate\n    prompt: p\n    steps: 5\n    sweep:\n"
     "      steps: [1, 2]\n", (7, 7), r"given both as a value and in sweep"),
    ("absolute output", "output: /tmp/x\ntasks:\n  - {id: a, kind: generate, prompt: x}\n", (1, 9), r"not an absolute path"),
    ("dotdot output", "output: a/../../x\ntasks:\n  - {id: a, kind: generate, prompt: x}\n", (1, 9), r"may not contain '\.\.'"),
    ("unknown variable", "tasks:\n  - {id: a, kind: import, source: '${foo}/x.bvh'}\n", (2, 35), r"unknown variable '\$\{foo\}'"),
    ("yaml syntax", "tasks:\n  - {id: a, kind: generate, prompt: x\n", (3, 1), r"invalid YAML"),
    ("unknown preset", "tasks:\n  - {id: a, kind: generate, prompt: x, skeleton: talll}\n", (2, 50),
     r"unknown skeleton 'talll' \(did you mean 'tall'\?\)"),
    ("comparison ref", "tasks:\n  - {id: a, kind: generate, prompt: x}\ncomparisons:\n  - id: c\n    rows:\n"
     "      - [a, b]\n", (6, 13), r"unknown task id 'b'"),
    ("columns mismatch", "tasks:\n  - {id: a, kind: generate, prompt: x}\ncomparisons:\n  - id: c\n"
     "    columns: [one, two]\n    rows:\n      - [a]\n", (7, 9), r"1 cells .* 'columns' lists 2"),
    ("text key", "tasks:\n  - {id: a, kind: generate, prompt: x}\non: 3\n", (3, 1), r"key 'on' must be text"),
    ("both frames and seconds", "tasks:\n  - {id: a, kind: generate, prompt: x, frames: 10, seconds: 2}\n", (2, 5),
     r"either 'frames' or 'seconds'"),
    ("odd render size", "tasks:\n  - {id: a, kind: generate, prompt: x, render: {width: 511}}\n", (2, 56),
     r"must be even"),
    ("no source prompt", "tasks:\n  - {id: a, kind: edit, source: x.bvh, prompt: y}\n", (2, 5),
     r"source_prompt is required"),
    ("study same method", "tasks:\n  - {id: a, kind: generate, prompt: x}\n  - {id: b, kind: generate, prompt: y}\n"
     "study:\n  items:\n    - {a: a, b: b}\n", (6, 7), r"both have method 'ours'"),
    ("study group ref", "tasks:\n  - {id: a, kind: generate, prompt: x, samples: 2}\n"
     "  - {id: b, kind: generate, prompt: y, method: base}\nstudy:\n  items:\n    - {a: a, b: b}\n", (6, 11),
     r"'a' expands into 2 tasks"),
    ("study attention criterion", "tasks:\n  - {id: a, kind: generate, prompt: x}\n"
     "  - {id: b, kind: generate, prompt: y, method: base}\nstudy:\n  items: [{a: a, b: b}]\n"
     "  criteria: [accuracy]\n  attention: {criteria: [quality]}\n", (7, 26), r"attention criterion 'quality'"),
    ("custom criterion without text", "tasks:\n  - {id: a, kind: generate, prompt: x}\n"
     "  - {id: b, kind: generate, prompt: y, method: base}\nstudy:\n  items: [{a: a, b: b}]\n"
     "  criteria: [style]\n", (6, 14), r"criterion 'style' is not a default one"),
    ("swept required field", "tasks:\n  - id: r\n    kind: retarget\n    source: x.bvh\n    sweep:\n"
     "      target_skeleton: [tall, talll]\n", (6, 31), r"unknown skeleton 'talll'"),
    ("swept required field type", "tasks:\n  - id: g\n    kind: generate\n    sweep:\n      prompt: [walk, 3]\n",
     (5, 22), r"sweep.prompt\[1\]: Input should be a valid string"),
    ("bad derived reference", "tasks:\n  - {id: w, kind: generate, prompt: x, samples: 2}\n"
     "  - {id: e, kind: retarget, source: w__sample-5, target_skeleton: tall}\n", (3, 37),
     r"does not expand into 'w__sample-5'.*w__sample-0, w__sample-1"),
]


@pytest.mark.parametrize("name,text,pos,pattern", CASES, ids=[c[0] for c in CASES])
def test_errors_name_file_line_column_and_expectation(tmp_path, name, text, pos, pattern):
    (tmp_path / "x.bvh").write_text("HIERARCHY\n")
    (tmp_path / "clip.txt").write_text("x")
    e = err(text, tmp_path)
    assert where(e) == pos, str(e)
    assert re.search(pattern, str(e)), str(e)
    assert str(e).startswith(f"{tmp_path / 'job.yaml'}:{pos[0]}:{pos[1]}: ")


def test_object_constructing_tags_do_nothing(tmp_path):
    marker = tmp_path / "pwned"
    text = f"x: !!python/object/apply:os.system ['touch {marker}']\ntasks: []\n"
    with pytest.raises(JobError, match="not allowed"):
        parse_job(text, tmp_path / "j.yaml")
    assert not marker.exists()


def test_alias_bomb_is_refused(tmp_path):
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    for k in range(1, 7):
        lines.append(f"a{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * 10) + "]")
    with pytest.raises(JobError, match="too large"):
        parse_job("\n".join(lines) + "\ntasks: []\n", tmp_path / "j.yaml")


def test_unreadable_job_files(tmp_path):
    with pytest.raises(JobError, match="cannot read job file"):
        load_job(tmp_path / "absent.yaml")
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes(b"tasks: []\n# caf\xe9\n")
    with pytest.raises(JobError, match="not UTF-8"):
        load_job(bad)
    (tmp_path / "dir.bvh").mkdir()
    e = err("tasks:\n  - {id: a, kind: import, source: dir.bvh}\n", tmp_path)
    assert "dir.bvh is a folder; expected a regular file" in str(e) and where(e) == (2, 35)  # says what it is
    if os.geteuid() != 0:  # root reads everything
        f = tmp_path / "locked.bvh"
        f.write_text("x")
        f.chmod(0)
        e = err("tasks:\n  - {id: a, kind: import, source: locked.bvh}\n", tmp_path)
        assert "cannot read" in str(e)


# ------------------------------------------------------------------------------------------------
# expansion and resolution
# ------------------------------------------------------------------------------------------------

SWEEP_JOB = """
defaults:
  seed: 10
  steps: 50
  edit: {w_tgt: 4.0}
  render: {width: 320, height: 240}
tasks:
  - {id: walk, kind: generate, prompt: a person walks forward, samples: 2, seconds: 3}
  - id: edit-sad
    kind: edit
    source: walk
    prompt: a person walks forward sadly
    steps: 80
    render: {filmstrip: 0}
    sweep:
      tau_min: [0.05, 0.1]
  - {id: tall, kind: retarget, source: edit-sad__tau_min-0.1__sample-1, target_skeleton: tall, seed: 3}
comparisons:
  - id: sweep
    rows:
      - [edit-sad]
      - {label: Walks, cells: [walk, null, tall]}
"""


def test_samples_sweeps_and_group_references_expand(tmp_path):
    job = parse_job(SWEEP_JOB, tmp_path / "j.yaml")
    ids = list(job.tasks)
    assert ids[:2] == ["walk__sample-0", "walk__sample-1"]
    assert set(ids[2:6]) == {f"edit-sad__tau_min-{t}__sample-{s}" for t in ("0.05", "0.1") for s in (0, 1)}
    assert ids[-1] == "tall"
    w0, w1 = job.tasks["walk__sample-0"], job.tasks["walk__sample-1"]
    assert (w0.params["seed"], w1.params["seed"]) == (10, 11)
    assert w0.params["seconds"] == 3 and w0.params["steps"] == 50 and w0.params["w_text"] == 2.0
    e = job.tasks["edit-sad__tau_min-0.1__sample-1"]
    assert e.source.task == "walk__sample-1" and e.deps == ("walk__sample-1",)
    assert e.params["tau_min"] == 0.1 and e.params["steps"] == 80 and e.params["w_tgt"] == 4.0
    assert e.params["w_src"] == 1.5 and e.params["source_prompt"] == "a person walks forward"
    assert e.render["width"] == 320 and e.render["filmstrip"] == 0 and w0.render["filmstrip"] == 8
    tall = job.tasks["tall"]
    assert tall.source.task == "edit-sad__tau_min-0.1__sample-1" and tall.skeleton.kind == "preset"
    assert tall.params["w_skel"] == 0.8 and tall.params["prompt"] == "" and tall.params["seed"] == 3
    assert job.groups["edit-sad"] == ids[2:6]
    (c,) = job.comparisons
    # a row of a whole group reads as the group; members read by their swept value, ids stay stable
    assert c.rows[0] == ("edit-sad", ids[2:6])
    assert e.label == "tau_min 0.1 (sample 1)" and w1.label == "walk (sample 1)"
    assert c.rows[1] == ("Walks", ["walk__sample-0", "walk__sample-1", None, "tall"])
    assert c.columns == ["1", "2", "3", "4"] and c.plots == ["contacts", "trajectory", "speed"]
    # run order puts every source before its users
    pos = {t: k for k, t in enumerate(ids)}
    assert all(pos[d] < pos[t.id] for t in job.tasks.values() for d in t.deps)


def test_members_are_named_by_value_in_references(tmp_path):
    text = SWEEP_JOB.replace("source: edit-sad__tau_min-0.1__sample-1", "source: 'edit-sad[tau_min=0.1, sample=1]'")
    text = text.replace("      - [edit-sad]\n", "      - [edit-sad]\n      - ['edit-sad[tau_min 0.05]', 'walk[sample 1]']\n")
    job = parse_job(text, tmp_path / "j.yaml")
    assert job.tasks["tall"].source.task == "edit-sad__tau_min-0.1__sample-1"
    (c,) = job.comparisons
    assert c.rows[1] == ("edit-sad[tau_min 0.05]", ["edit-sad__tau_min-0.05__sample-0",
                                                    "edit-sad__tau_min-0.05__sample-1", "walk__sample-1"])
    bad = text.replace("'walk[sample 1]'", "'walk[sample 7]'")
    e = err(bad, tmp_path)
    assert "no member of 'walk' has the value 'sample 7'" in str(e) and "walk[sample 1]" in str(e)
    e = err(text.replace("'walk[sample 1]'", "'tall[x]'"), tmp_path)
    assert "task 'tall' has no sweep or samples to pick from" in str(e)


def test_path_sweeps_read_as_character_names(tmp_path):
    data = tmp_path / "data"
    for name in ("BigVegas", "Kaya"):
        (data / "mixamo" / name).mkdir(parents=True)
        (data / "mixamo" / "tpose").mkdir(exist_ok=True)
        (data / "mixamo" / "tpose" / f"{name}.bvh.gz").write_bytes(b"\x1f\x8bx")
    (tmp_path / "src.npz").write_bytes(b"PK\x03\x04")
    (tmp_path / "j.yaml").write_text("""
tasks:
  - {id: source, kind: import, source: src.npz, prompt: p}
  - id: to-char
    kind: retarget
    source: source
    sweep:
      target_skeleton: ['${data_root}/mixamo/BigVegas', '${data_root}/mixamo/Kaya']
comparisons:
  - {id: c, rows: [{label: K, cells: [source, 'to-char[Kaya]']}]}
""")
    job = load_job(tmp_path / "j.yaml", data_root=data)
    assert job.tasks["to-char__target_skeleton-bigvegas"].label == "BigVegas"
    assert job.comparisons[0].rows[0] == ("K", ["source", "to-char__target_skeleton-kaya"])


def test_comparison_group_expands_in_place(tmp_path):
    text = SWEEP_JOB.replace("    rows:\n      - [edit-sad]\n", "    columns: [a, b, c, d, e]\n    rows:\n").replace(
        "cells: [walk, null, tall]", "cells: [walk, null, tall, walk__sample-0]")
    job = parse_job(text, tmp_path / "j.yaml")
    (c,) = job.comparisons
    assert c.rows == [("Walks", ["walk__sample-0", "walk__sample-1", None, "tall", "walk__sample-0"])]
    assert c.columns == ["a", "b", "c", "d", "e"]
    e = err(text.replace("columns: [a, b, c, d, e]", "columns: [a, b, c, d]"), tmp_path)
    assert "5 cells (after expanding sweeps/samples)" in str(e)


def test_derived_id_collision_is_an_error(tmp_path):
    text = ("tasks:\n  - {id: a, kind: generate, prompt: x, sweep: {seed: [1, 2]}}\n"
            "  - {id: a__seed-1, kind: generate, prompt: y}\n")
    e = err(text, tmp_path)
    assert "duplicate task id 'a__seed-1'" in str(e)


def test_paths_are_relative_to_the_job_file_and_data_root(tmp_path):
    sub = tmp_path / "jobs"
    sub.mkdir()
    data = tmp_path / "data"
    (data / "chars" / "Zed").mkdir(parents=True)
    (data / "chars" / "tpose").mkdir()
    # first bytes that fit the suffixes (validation sniffs them: gzip, BVH text, zip)
    (data / "chars" / "tpose" / "Zed.bvh.gz").write_bytes(b"\x1f\x8bx")
    (data / "clip.bvh").write_text("HIERARCHY\n")
    (tmp_path / "local.npz").write_bytes(b"PK\x03\x04")
    text = """
tasks:
  - {id: a, kind: import, source: ../local.npz, prompt: p}
  - {id: b, kind: import, source: '${data_root}/clip.bvh', prompt: q}
  - {id: c, kind: retarget, source: a, target_skeleton: '${data_root}/chars/Zed'}
  - {id: d, kind: retarget, source: b, target_skeleton: '${data_root}/chars/tpose/Zed.bvh.gz'}
"""
    (sub / "j.yaml").write_text(text)
    job = load_job(sub / "j.yaml", data_root=data)
    assert job.tasks["a"].source.file == str(tmp_path / "local.npz")
    assert job.tasks["b"].source.file == str(data / "clip.bvh")
    c = job.tasks["c"].skeleton
    assert (c.kind, c.name, c.tpose) == ("character", "Zed", str(data / "chars" / "tpose" / "Zed.bvh.gz"))
    assert job.tasks["d"].skeleton.kind == "bvh"
    os.environ["FLOWREEL_DATA_ROOT"] = str(data)
    try:
        assert load_job(sub / "j.yaml").data_root == data.resolve()
    finally:
        del os.environ["FLOWREEL_DATA_ROOT"]


# ------------------------------------------------------------------------------------------------
# outputs cannot escape the output folder
# ------------------------------------------------------------------------------------------------

def test_dotdot_ids_are_rejected(tmp_path):
    for bad in ("../x", "..", "a/b", "/abs"):
        e = err(f"tasks:\n  - {{id: '{bad}', kind: generate, prompt: x}}\n", tmp_path)
        assert "expected a slug" in str(e)
    with pytest.raises(InputError):
        safe_output_path(tmp_path, "..", "x")
    with pytest.raises(InputError):
        Layout(tmp_path).task_dir("..")


def test_absolute_output_paths_are_rejected(tmp_path):
    for bad in ("/tmp/out", "~/out", "C:/out"):
        e = err(f"output: '{bad}'\ntasks:\n  - {{id: a, kind: generate, prompt: x}}\n", tmp_path)
        assert "absolute" in str(e)
    with pytest.raises(InputError):
        safe_output_path(tmp_path, "/etc")


def test_symlinks_pointing_outside_are_rejected(tmp_path):
    root = tmp_path / "out"
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    root.mkdir()
    job = parse_job("name: demo\ntasks:\n  - {id: walk, kind: generate, prompt: x}\n", tmp_path / "j.yaml")
    # the job folder is a symlink leading outside the output root
    (root / "demo").symlink_to(outside, target_is_directory=True)
    with pytest.raises(InputError, match="outside the output folder"):
        job.output_dir(root)
    assert main(["validate", str(tmp_path / "j.yaml"), "--out-root", str(root)]) == 2
    (root / "demo").unlink()
    # a task folder inside the job folder is a symlink leading outside
    lay = Layout(job.output_dir(root))
    (lay.root / "tasks").mkdir(parents=True)
    (lay.root / "tasks" / "walk").symlink_to(outside, target_is_directory=True)
    with pytest.raises(InputError, match="outside"):
        lay.video("walk")
    # a symlink that stays inside is fine
    (lay.root / "tasks" / "walk").unlink()
    (lay.root / "real").mkdir()
    (lay.root / "tasks" / "walk").symlink_to(lay.root / "real", target_is_directory=True)
    assert lay.video("walk").name == "video.mp4"


# ------------------------------------------------------------------------------------------------
# example jobs and the validate command
# ------------------------------------------------------------------------------------------------

EXAMPLES = sorted((REPO / "jobs").glob("*.yaml"))


def test_there_are_example_jobs():
    names = {p.stem for p in EXAMPLES}
    assert {"demo", "supplementary", "retarget-gallery", "user-study", "ci-render-check"} <= names


#: example jobs whose input files are generated, not committed (CC BY-NC derived): the script that
#: makes them (`make(data_root, out_dir)`), run into a temporary copy where the repo has none
GENERATED_INPUTS = {"compare-methods": "make_compare_fixtures.py"}


def _with_generated_inputs(path: Path, data_root: Path, tmp: Path) -> Path:
    script = GENERATED_INPUTS.get(path.stem)
    made = path.parent / path.stem
    if script is None or (made.is_dir() and any(p.name != ".gitignore" for p in made.iterdir())):
        return path
    import importlib.util

    if not (data_root / "bandai2").is_dir():
        pytest.skip(f"{path.name} needs inputs made from {data_root / 'bandai2'}, which is absent")
    spec = importlib.util.spec_from_file_location(path.stem, REPO / "scripts" / script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.make(data_root, tmp / path.stem)
    copy = tmp / path.name
    copy.write_text(path.read_text())
    return copy


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_jobs_validate(path, data_root, tmp_path):
    path = _with_generated_inputs(path, data_root, tmp_path)
    job = load_job(path, data_root=data_root)
    assert job.tasks
    for t in job.tasks.values():
        for ref in (t.source, ):
            if ref is not None and ref.file:
                assert Path(ref.file).is_file()


def test_validate_cli_text_and_json(tmp_path, capsys):
    (tmp_path / "j.yaml").write_text(SWEEP_JOB)
    assert main(["validate", str(tmp_path / "j.yaml")]) == 0
    out = capsys.readouterr().out
    assert "edit-sad__tau_min-0.05__sample-0" in out and "ok:" in out
    assert main(["validate", "--json", str(tmp_path / "j.yaml")]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["ok"] and len(d["job"]["tasks"]) == 7
    assert d["job"]["tasks"][0]["params"]["seed"] == 10
    (tmp_path / "bad.yaml").write_text("tasks:\n  - {id: a, kind: generate, prompt: x, stepz: 3}\n")
    assert main(["validate", str(tmp_path / "bad.yaml"), str(tmp_path / "j.yaml")]) == 2
    captured = capsys.readouterr()
    assert f"{tmp_path / 'bad.yaml'}:2:40: " in captured.err and "did you mean 'steps'" in captured.err


def test_sampler_defaults_are_per_kind_and_the_commands_own(tmp_path):
    """With no `steps` anywhere each kind takes its own default (flowcore.base.defaults, what
    `flowreel generate/edit/retarget` use); `defaults.steps` or a task's `steps` override them."""
    from flowcore.base import defaults as D
    from flowcore.cli import edit, generate, retarget
    import argparse

    text = """
tasks:
  - {id: g, kind: generate, prompt: a person walks}
  - {id: e, kind: edit, source: g, prompt: a person walks sadly}
  - {id: r, kind: retarget, source: g, target_skeleton: child}
  - {id: er, kind: edit_retarget, source: g, prompt: a person walks sadly, target_skeleton: child}
  - {id: g7, kind: generate, prompt: a person walks, steps: 7}
"""
    job = parse_job(text, tmp_path / "j.yaml")
    p = {t: job.tasks[t].params for t in job.tasks}
    assert (p["g"]["steps"], p["g"]["solver"]) == (D.GENERATE.steps, D.GENERATE.solver)
    assert p["e"]["steps"] == p["er"]["steps"] == D.EDIT.steps
    assert p["r"]["steps"] == D.RETARGET.steps
    assert p["g7"]["steps"] == 7
    # transports record the integrator they use (Euler), not the generation solver
    assert p["e"]["solver"] == p["r"]["solver"] == p["er"]["solver"] == D.TRANSPORT_SOLVER == "euler"
    assert p["r"]["floor"] is D.RETARGET.floor
    for mod, d, argv in ((generate, D.GENERATE, ["generate", "--prompt", "x"]),
                         (edit, D.EDIT, ["edit", "--source", "s.bvh", "--prompt", "x"]),
                         (retarget, D.RETARGET, ["retarget", "--source", "s.bvh", "--target-skeleton", "child"])):
        ap = argparse.ArgumentParser()
        mod.register(ap.add_subparsers())
        assert ap.parse_args(argv).steps == d.steps
    job = parse_job("defaults: {steps: 3}\n" + text, tmp_path / "j.yaml")
    assert {job.tasks[t].params["steps"] for t in ("g", "e", "r", "er")} == {3}


def test_generate_heading_is_a_job_key_with_the_commands_default(tmp_path):
    """`heading` (where a generated motion's facing is decoded from) is validated, defaults to
    flowcore.base.defaults.GENERATE.heading, and only enters a task's params when it is not the
    default (so default tasks keep their cache keys)."""
    from flowcore.base import defaults as D

    job = parse_job("""
tasks:
  - {id: a, kind: generate, prompt: a person walks}
  - {id: b, kind: generate, prompt: a person walks, heading: ret}
  - {id: c, kind: generate, prompt: a person walks, heading: gen}
""", tmp_path / "j.yaml")
    p = {t: job.tasks[t].params for t in job.tasks}
    assert "heading" not in p["a"] and p["b"]["heading"] == "ret"
    assert ("heading" in p["c"]) == (D.GENERATE.heading != "gen")
    assert D.GenerateParams.from_params(p["a"]).heading == D.GENERATE.heading
    with pytest.raises(JobError, match="heading"):
        parse_job("tasks:\n  - {id: a, kind: generate, prompt: p, heading: sideways}\n", tmp_path / "k.yaml")
    job = parse_job("defaults: {generate: {heading: ret}}\ntasks:\n  - {id: a, kind: generate, prompt: p}\n",
                    tmp_path / "l.yaml")
    assert job.tasks["a"].params.get("heading", D.GENERATE.heading) == "ret"
