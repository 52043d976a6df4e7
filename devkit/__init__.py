"""devkit: development helpers for flowreel's tests and benchmarks only; never shipped.

Not in the wheel (pyproject's `packages` lists flowcore and renderer only), and nothing in
`flowcore/` or `renderer/` may import it. It runs from a checkout: tests get the repository root
on `sys.path` from pytest (`pythonpath` in pyproject), benchmarks insert it themselves.

- `devkit.synthetic`: a procedural 22-joint walking figure (`walking_character`, `walk`, `tpose`)
  for scenes that must render without the shared mocap data.
- `devkit.browser`: headless Debian chromium one-shots (`find_chromium`, `dump_dom`,
  `extract_result`, `probe_video_playback`).
- `devkit.devtools`: `Chromium().open(path) -> Page`, real-time page tests over the DevTools
  protocol (`--remote-debugging-pipe`).
"""
