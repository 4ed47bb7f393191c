"""The photogrammetry: camera and rig models, mark detection, the joint adjustment, arm
registration, dense matching and the DEM, targets and commands, the LAZMA-LR alignment.

Pure library code: it imports only ``pipeline.common`` and third-party packages, never the
engine, the session model, QA or the stages (checked by import-linter, ``pyproject.toml``).
"""
