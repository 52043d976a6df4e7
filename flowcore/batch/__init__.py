"""Layer 5, the batch application: YAML job files (jobs), the runner that plans, executes, caches and
renders them into pages (runner), blinded user studies (study) and the one bridge from a Motion to
the renderer's arrays (character).

May import every layer below and `renderer` (with the CLI, the only layer that does).
"""
