"""Layer 6, the command line: `flowreel` (main.py dispatches) and one module per sub-command, each
defining `register(subparsers)`.

Owns argument parsing, progress bars and printing; the work is done by the layers below.
May import every flowcore layer and `renderer`. Nothing imports it (except `flowcore.__main__`).
Modules import heavy dependencies (torch, moderngl) inside their run functions, so that
`flowreel --help` stays fast.
"""
