"""Quality assurance: the HTML report, the summary across sessions, evaluation against a
simulated session's truth. It reads artifacts; it never imports the engine's runner."""
