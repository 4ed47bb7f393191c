"""The session: the validated manifest (``session.yaml``) and the folder it describes."""
