"""Stereo-session photogrammetry pipeline (Luna-Glob sampling-arm workspace).

The engine (``pipeline.engine.runner``) runs the stages declared in ``configs/pipeline.yaml``
on one session folder (``../shared/spec/SESSION_FORMAT.md``).
"""

FORMAT = "stereo-session/1"
__version__ = "0.1.0"
