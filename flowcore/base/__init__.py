"""Layer 0, the base: what every layer shares and that knows no motion.

errors (FlowreelError, InputError with file:line), atomic (the one way to write a file), defaults
(the one place for every default a command, a job and an evaluation read).
Imports nothing from flowcore and nothing heavy (no numpy, no torch at import).
"""
