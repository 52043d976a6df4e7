"""Errors raised by the renderer. The renderer does not import flowcore, so it has its own types;
`flowcore.cli.render` maps them onto `flowcore.base.errors` and exit codes."""

from __future__ import annotations


class RenderError(Exception):
    """Base class for everything the renderer raises on purpose."""


class RenderInputError(RenderError, ValueError):
    """Arrays or settings that cannot be drawn (wrong shapes, NaNs, impossible sizes)."""


class GLUnavailableError(RenderError):
    """No off-screen OpenGL context could be created; the message names the missing Debian packages."""


class EncoderError(RenderError):
    """ffmpeg failed or is missing; the message carries the tail of ffmpeg's own error output."""
