"""Bench simulator: renders complete stereo sessions (stereo-session/1) with ground truth.

Public API: :func:`render_session` (render a scene into a folder) and
:func:`ensure_session` (cached render under ``.cache/sessions``).
"""
from .cache import ensure_session
from .session import render_session

__all__ = ["render_session", "ensure_session"]
