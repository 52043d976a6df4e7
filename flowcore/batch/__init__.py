"""Layer 5, the batch application: YAML job files (jobs) and their run: the orchestration (runner),
task plans, cache keys and code versions (planning), the output folder and its lock (layout), model
execution (execution), rendering and the render pool (rendering), comparison and index pages
(pages), task records and run.json (manifest), blinded user studies (study) and the one bridge from
a Motion to the renderer's arrays (character).

May import every layer below and `renderer` (with the CLI, the only layer that does).
"""
