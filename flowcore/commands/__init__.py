"""One module per `flowreel` sub-command; each defines `register(subparsers)`.

Modules import heavy dependencies (torch, moderngl) inside their run functions, so that
`flowreel --help` stays fast.
"""
